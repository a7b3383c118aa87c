//! The terminal labeler (issue 3): key -> `Action` -> `State::update(Event)` -> effects (records
//! to append) -> `render::draw`, a pure function of the state. Layers, lowest first: halfblock,
//! graphics (detect, fit, markers, encode) and pool; app (the state); screen (what is on screen
//! and which pictures are wanted); render and background (decode and encode ahead); run.

pub mod app;
pub mod background;
pub mod claims;
pub mod graphics;
pub mod halfblock;
pub mod hangup;
pub mod keys;
pub mod pool;
pub mod prefetch;
pub mod render;
pub mod resume;
pub mod run;
pub mod screen;
pub mod watchdog;

/// The test pty lives with the test code (tests/common/pty.rs); unit tests here include it once.
#[cfg(test)]
#[path = "../../tests/common/pty.rs"]
pub(crate) mod testpty;
