//! Pure label data: the format, pair planning, shards, merging, CSV interop. No terminal, no torch.
//!
//! - `format`: the data model (points, pairs, labels, records) and its validation.
//! - `plan`: sampling pairs on a set of images; plan files.
//! - `shard`: append-only JSON Lines shards (write + fsync, read, retractions).
//! - `files`: reading any label file (shards, directories, labels files); the labels file format.
//! - `merge`: union of sources, duplicates, conflicts, agreement.
//! - `progress`: the lead's view: pace per annotator and progress against a plan.
//! - `csv`: the paper's reference CSV, export and import.
//! - `validate`: checking files and plans against each other and the images.
//! - `io`: named reads and JSON error positions (atomic writes are `crate::fsio`).

pub mod csv;
pub mod files;
pub mod format;
pub mod io;
pub mod merge;
pub mod plan;
pub mod progress;
pub mod shard;
pub mod validate;
