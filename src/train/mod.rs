//! Training, evaluation and prediction with tch (feature `train`).
//!
//! `config` says what a run is asked to do (plain Rust: the CLI parses into it in every build).
//! `model` is the network, `loss` the pairwise losses, `data` turns label files and images into
//! items and `augment` items into batches; `mean_teacher` is one training step, `trainer` the
//! loop, `resume` continues a stopped run, `run_dir` names and writes a run's files and
//! `checkpoint` saves and loads them (`pth` reads PyTorch files safely, `names` maps their
//! tensor names). `stream` decodes batches from disk when the image cache would pass its
//! `budget`. `infer` predicts maps and scores labels, with `fold`'s BatchNorm-folded network (on
//! `onednn`'s fused convolutions where they work). `malloc` keeps glibc from unmapping and re-zeroing large tensors between steps. `adam` is the optimizer, in plain
//! tensor ops so that `--resume` can save and restore its state. `segment` (with
//! `segment_data`) trains the segmentation baseline on class masks; `tier_eval` scores either
//! kind of model on tiers (Table IV). `active` picks a plan's next round of pairs where a
//! committee of the run's predictions disagrees.

pub mod budget;
pub mod config;

#[cfg(feature = "train")]
pub mod active;
#[cfg(feature = "train")]
pub mod adam;
#[cfg(feature = "train")]
pub mod augment;
#[cfg(feature = "train")]
pub mod bench;
#[cfg(feature = "train")]
pub mod checkpoint;
#[cfg(feature = "train")]
pub mod compare;
#[cfg(feature = "train")]
pub mod data;
#[cfg(feature = "train")]
pub mod dataset;
#[cfg(feature = "train")]
pub mod demo;
#[cfg(feature = "train")]
pub mod dry_run;
#[cfg(feature = "train")]
pub mod export;
#[cfg(feature = "train")]
pub mod fold;
#[cfg(feature = "train")]
pub mod infer;
#[cfg(feature = "train")]
pub mod loss;
#[cfg(feature = "train")]
pub mod malloc;
#[cfg(feature = "train")]
pub mod mean_teacher;
#[cfg(feature = "train")]
pub mod model;
#[cfg(feature = "train")]
pub mod names;
#[cfg(feature = "train")]
pub mod onednn;
#[cfg(feature = "train")]
pub mod predict;
#[cfg(feature = "train")]
pub mod pth;
#[cfg(feature = "train")]
pub mod resume;
#[cfg(feature = "train")]
pub mod run_dir;
#[cfg(feature = "train")]
pub mod seeds;
#[cfg(feature = "train")]
pub mod segment;
#[cfg(feature = "train")]
pub mod segment_data;
#[cfg(feature = "train")]
pub mod stream;
#[cfg(feature = "train")]
pub mod study;
#[cfg(all(test, feature = "train"))]
mod test_support;
#[cfg(feature = "train")]
pub mod tier_eval;
#[cfg(feature = "train")]
pub mod torch_rng;
#[cfg(feature = "train")]
pub mod trainer;
