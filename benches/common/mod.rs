#![allow(dead_code)] // each bench uses a part of it
//! What the hand-timed benches share.

/// True under `cargo bench`, which passes `--bench`. Under `cargo test --all-targets` each bench
/// runs once as a smoke test (criterion runs every function once), so the hand-timed parts shrink
/// to a few iterations there: CI checks that they work, not how fast.
pub fn measuring() -> bool {
    std::env::args().any(|a| a == "--bench")
}

/// `full` when measuring, else `smoke`.
pub fn scaled(full: usize, smoke: usize) -> usize {
    if measuring() {
        full
    } else {
        smoke
    }
}
