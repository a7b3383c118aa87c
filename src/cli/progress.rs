//! Progress bars for long commands; hidden when stderr is not a terminal (scripts, tests).

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressFinish, ProgressStyle};

/// A bar with a message and a count; its length is set once known. Dropped unfinished (an
/// error returned mid-way), it clears itself, so the error is not printed after a stale bar.
pub fn bar(message: &'static str) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr())
        .with_finish(ProgressFinish::AndClear);
    bar.set_style(
        ProgressStyle::with_template("{msg} {bar:30} {pos}/{len} ({eta})").expect("valid template"),
    );
    bar.set_message(message);
    bar
}

/// A line of a long run (train, demo, study): warnings and notes to stderr, where they are not
/// lost among the progress lines (and a script piping stdout still sees them), the rest to
/// stdout. Unlike `println!`, a standard output that has gone (the pipe's reader quit, the SSH
/// session dropped) does not panic: the run goes on to its checkpoint, unheard.
pub fn say(line: String) {
    use std::io::Write;
    let _ = if line.starts_with("warning:") || line.starts_with("note:") {
        writeln!(std::io::stderr(), "{line}")
    } else {
        writeln!(std::io::stdout(), "{line}")
    };
}
