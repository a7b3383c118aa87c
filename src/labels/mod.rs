//! Pure label data: the format, pair planning, shards, merging, CSV interop. No terminal, no torch.
//!
//! - `format`: the data model (points, pairs, labels, records) and its validation.
//! - `plan`: sampling pairs on a set of images; plan files.
//! - `shard`: append-only JSON Lines shards (write + fsync, read, retractions).
//! - `files`: reading any label file (shards, directories, labels files); the labels file format.
//! - `io`: atomic writes.

pub mod files;
pub mod format;
pub mod io;
pub mod plan;
pub mod shard;
