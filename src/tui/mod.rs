//! The terminal labeler (issue 3): key -> `Action` -> `State::update` -> effects (records to
//! append) -> `render::draw`, a pure function of the state.

pub mod app;
pub mod graphics;
pub mod halfblock;
pub mod keys;
pub mod prefetch;
pub mod render;
pub mod resume;
pub mod run;
pub mod watchdog;
