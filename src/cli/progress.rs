//! Progress bars for long commands; hidden when stderr is not a terminal (scripts, tests).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A bar with a message and a count; its length is set once known.
pub fn bar(message: &'static str) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} ({eta})").expect("valid template"),
    );
    bar.set_message(message);
    bar
}
