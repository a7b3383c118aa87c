//! Pure label data: the format, pair planning, shards, merging, CSV interop. No terminal, no torch.

pub mod format;
