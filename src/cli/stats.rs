//! `wrizz stats`: label counts, conflicts, agreement and self-agreement of label files, each
//! annotator's pace and, with `--plan`, progress against the plan; `--watch` redraws it.

use anyhow::Result;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::labels::files::load_label_files;
use crate::labels::format::PairLabel;
use crate::labels::merge::{merge_sources, render_summary, ConflictPolicy, Merged};
use crate::labels::plan::Plan;
use crate::labels::progress::{progress, team_pace, AnnotatorProgress, Progress, TeamPace};

/// Arguments of `wrizz stats`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Counts are of effective labels: retracted (undone) labels are gone and exact duplicates count \
once; `labels` excludes skipped pairs. Conflicts are counted, not resolved, unless --conflicts \
says otherwise. Repeat answers (second answers to pairs the plan marked `repeat`) are not \
labels: they give self-agreement, each annotator's repeat answer against their first answer.

Timing counts every answer (labels, skips, repeats: each is a pair looked at). Seconds per \
label: median and p90 of shown_ms. Labels per hour: answers per hour of active labeling, where \
an annotator's answers form sessions split at pauses over 5 minutes, each session lasting from \
its first pair shown to its last answer. The team's rate is the sum of the annotators' rates, \
and the ETA is the answers still to give (with --plan) at that rate: as if everyone keeps \
labeling at once at their pace.

With --json one object is printed with keys labels, skipped, duplicates, conflicts, dropped, \
policy, annotators, by_kind, by_value, conflicts_by_annotators, agreement, conflict_list, \
repeats, self_agreement, seconds_per_label, labels_per_hour, active_hours, untimed, set_aside_read \
(labels read from labels files' set_aside) and, with \
--plan, progress (done, total, skipped, remaining, overlap_waiting, repeats_waiting, \
answers_left, not_in_plan, eta_hours); each annotator also gets seconds_per_label, \
labels_per_hour, active_hours and, with --plan, progress (done, total, skipped).")]
pub struct Args {
    /// Shards (*.jsonl), directories of shards and labels files.
    #[arg(required = true, value_name = "FILE")]
    pub inputs: Vec<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Count as if merged with this policy (default: keep everything).
    #[arg(long, value_enum, default_value_t = ConflictPolicy::KeepAll)]
    pub conflicts: ConflictPolicy,
    /// Progress against this plan: pairs done, skipped and left, and the team's ETA.
    #[arg(long, value_name = "PLAN.json")]
    pub plan: Option<PathBuf>,
    /// Redraw in place every --interval seconds, re-reading everything, until Ctrl-C.
    #[arg(long, conflicts_with = "json")]
    pub watch: bool,
    /// Seconds between redraws with --watch.
    #[arg(allow_negative_numbers = true, long, value_name = "SECONDS", default_value_t = 5.0,
          value_parser = crate::train::config::ranges::positive)]
    pub interval: f64,
}

/// Everything `stats` prints, gathered from the files once.
struct Report {
    merged: Merged,
    /// Labels read from labels files' `set_aside` (votes a merge dropped, repeat answers): stats
    /// merges them again, so its counts include them; the table says how many there were.
    set_aside: usize,
    pace: TeamPace,
    progress: Option<(Progress, BTreeMap<String, AnnotatorProgress>)>,
}

impl Report {
    fn gather(args: &Args) -> Result<Report> {
        let plan = args.plan.as_deref().map(Plan::load).transpose()?;
        let sources = load_label_files(&args.inputs)?;
        let set_aside = sources.iter().map(|s| s.set_aside.len()).sum();
        let (pace, progress) = {
            // A labels file's set-aside labels were answered too.
            let all: Vec<&PairLabel> = sources
                .iter()
                .flat_map(|s| s.labels.iter().chain(&s.set_aside))
                .collect();
            let pace = team_pace(&all);
            let rate = pace.team.labels_per_hour;
            (pace, plan.map(|p| progress(&p.pairs, &all, rate)))
        };
        Ok(Report {
            merged: merge_sources(sources, args.conflicts),
            set_aside,
            pace,
            progress,
        })
    }

    /// The summary's JSON with the pace and progress added (every summary key unchanged).
    fn json(&self) -> Result<serde_json::Value> {
        use serde_json::to_value;
        let mut v = to_value(&self.merged.summary)?;
        let team = &self.pace.team;
        v["seconds_per_label"] = to_value(team.seconds_per_label)?;
        v["labels_per_hour"] = to_value(team.labels_per_hour)?;
        v["active_hours"] = to_value(team.active_hours)?;
        v["untimed"] = to_value(self.pace.untimed)?;
        v["set_aside_read"] = to_value(self.set_aside)?;
        for (who, p) in &self.pace.annotators {
            let a = &mut v["annotators"][who.as_str()];
            a["seconds_per_label"] = to_value(p.seconds_per_label)?;
            a["labels_per_hour"] = to_value(p.labels_per_hour)?;
            a["active_hours"] = to_value(p.active_hours)?;
        }
        if let Some((progress, per)) = &self.progress {
            v["progress"] = to_value(progress)?;
            for (who, p) in per {
                v["annotators"][who.as_str()]["progress"] = to_value(p)?;
            }
        }
        Ok(v)
    }

    /// The summary table, then progress and pace.
    fn table(&self) -> String {
        let mut out = render_summary(&self.merged.summary);
        if self.set_aside > 0 {
            let _ = writeln!(
                out,
                "set aside read    {:>8}   (of the labels above: votes a merge dropped and repeat answers, kept in labels files and merged again here with --conflicts {})",
                self.set_aside,
                crate::labels::merge::policy_name(self.merged.summary.policy)
            );
        }
        if let Some((p, _)) = &self.progress {
            render_progress(&mut out, p);
        }
        render_pace(&mut out, &self.pace, self.progress.as_ref().map(|p| &p.1));
        out
    }
}

fn render_progress(out: &mut String, p: &Progress) {
    let share = if p.total > 0 {
        100.0 * p.done as f64 / p.total as f64
    } else {
        0.0
    };
    let _ = writeln!(
        out,
        "progress          {:>8}   of {} planned pairs labeled ({share:.1}%), {} skipped, {} to do",
        p.done, p.total, p.skipped, p.remaining
    );
    if p.overlap_waiting > 0 {
        let _ = writeln!(
            out,
            "  overlap waiting {:>8}   (pairs with one annotator of two)",
            p.overlap_waiting
        );
    }
    if p.repeats_waiting > 0 {
        let _ = writeln!(
            out,
            "  repeats waiting {:>8}   (second answers still to give)",
            p.repeats_waiting
        );
    }
    let eta = p.eta_hours.map_or_else(
        || "n/a (no timed answers yet)".to_string(),
        |h| format!("{} at the team's pace", duration(h)),
    );
    let _ = writeln!(
        out,
        "ETA               {:>8}   answers left, {eta}",
        p.answers_left
    );
    if p.not_in_plan > 0 {
        let _ = writeln!(
            out,
            "not in the plan   {:>8}   pairs labeled that the plan does not have",
            p.not_in_plan
        );
    }
}

fn render_pace(
    out: &mut String,
    pace: &TeamPace,
    per: Option<&BTreeMap<String, AnnotatorProgress>>,
) {
    let secs = |s: Option<f64>| s.map_or("n/a".to_string(), |s| format!("{s:.1}"));
    let rate = |r: Option<f64>| r.map_or("n/a".to_string(), |r| format!("{r:.0}"));
    let t = &pace.team;
    if t.answers == 0 {
        let _ = writeln!(
            out,
            "seconds per label n/a (no timed answers{})",
            if pace.untimed > 0 {
                format!(
                    "; {} without time",
                    crate::count(pace.untimed, "answer", "answers")
                )
            } else {
                String::new()
            }
        );
        return;
    }
    let _ = writeln!(
        out,
        "seconds per label median {} s, p90 {} s over {} timed answers, team {} labels/hour{}",
        secs(t.seconds_per_label.median),
        secs(t.seconds_per_label.p90),
        t.answers,
        rate(t.labels_per_hour),
        if pace.untimed > 0 {
            format!(" ({} answers without time)", pace.untimed)
        } else {
            String::new()
        }
    );
    if pace.annotators.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "pace                 labels/h  median s  p90 s  active{}",
        if per.is_some() { "  plan done" } else { "" }
    );
    for (who, p) in &pace.annotators {
        let done = per.map_or(String::new(), |per| {
            format!("  {:>9}", per.get(who).map_or(0, |a| a.done))
        });
        let _ = writeln!(
            out,
            "  {who:<18} {:>8}  {:>8}  {:>5}  {:>6}{done}",
            rate(p.labels_per_hour),
            secs(p.seconds_per_label.median),
            secs(p.seconds_per_label.p90),
            duration(p.active_hours),
        );
    }
}

/// Hours as "2h 05m" or "7m".
fn duration(hours: f64) -> String {
    let minutes = (hours * 60.0).round() as u64;
    if minutes >= 60 {
        format!("{}h {:02}m", minutes / 60, minutes % 60)
    } else {
        format!("{minutes}m")
    }
}

pub fn run(args: Args) -> Result<()> {
    if args.watch {
        return watch(&args);
    }
    let report = Report::gather(&args)?;
    if args.json {
        for w in &report.merged.warnings {
            eprintln!("warning: {w}");
        }
        println!("{}", serde_json::to_string_pretty(&report.json()?)?);
    } else {
        print!("{}", report.table());
        crate::cli::merge::print_findings(&report.merged);
    }
    Ok(())
}

/// The alternate screen with the cursor hidden, left (and the cursor shown) when dropped,
/// also on an error or a panic.
struct Screen;

impl Screen {
    fn enter() -> Result<Screen> {
        crossterm::execute!(
            std::io::stdout(),
            crossterm::terminal::EnterAlternateScreen,
            crossterm::cursor::Hide
        )?;
        Ok(Screen)
    }
}

impl Drop for Screen {
    fn drop(&mut self) {
        let _ = crossterm::execute!(
            std::io::stdout(),
            crossterm::terminal::LeaveAlternateScreen,
            crossterm::cursor::Show
        );
    }
}

// One frame of --watch: the table, or what went wrong this time (a file mid-copy, say).
fn frame(args: &Args) -> String {
    let head = format!(
        "wrizz stats at {}, every {} s; Ctrl-C to quit\n\n",
        crate::labels::format::now_utc(),
        args.interval
    );
    match Report::gather(args) {
        Ok(r) => head + &r.table() + &frame_warnings(&r.merged.warnings),
        Err(e) => format!("{head}error: {e:#}\n(trying again at the next refresh)\n"),
    }
}

/// How many warnings a --watch frame shows in full: enough for a wrong folder ("no shards")
/// to be read on screen, not so many that they push the table away.
const WARNINGS_SHOWN: usize = 3;

/// A frame's warnings: the first few as plain stats prints them, then how many more.
fn frame_warnings(warnings: &[String]) -> String {
    let mut out = String::new();
    for w in warnings.iter().take(WARNINGS_SHOWN) {
        let _ = writeln!(out, "warning: {w}");
    }
    let more = warnings.len().saturating_sub(WARNINGS_SHOWN);
    if more > 0 {
        let _ = writeln!(
            out,
            "... and {} (run without --watch to see them)",
            crate::count(more, "more warning", "more warnings")
        );
    }
    out
}

/// Redraws the report in place until SIGINT, SIGTERM or SIGHUP, then prints the last frame on
/// the normal screen. No raw mode: Ctrl-C is a signal, and it works over SSH with no X.
fn watch(args: &Args) -> Result<()> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [SIGINT, SIGTERM, SIGHUP] {
        signal_hook::flag::register(sig, Arc::clone(&stop))?;
    }
    let every = Duration::from_secs_f64(args.interval);
    let mut last = String::new();
    {
        let _screen = Screen::enter()?;
        let mut out = std::io::stdout();
        while !stop.load(Ordering::Relaxed) {
            last = frame(args);
            let mut bytes = String::from("\x1b[H");
            for line in last.lines() {
                // Clear what a longer line of the previous frame left, line by line: no flicker.
                bytes.push_str(line);
                bytes.push_str("\x1b[K\r\n");
            }
            bytes.push_str("\x1b[J");
            out.write_all(bytes.as_bytes())?;
            out.flush()?;
            let start = Instant::now();
            while start.elapsed() < every && !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(50).min(every));
            }
        }
    }
    print!("{last}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_watch_frame_shows_that_a_folder_holds_no_shards() {
        let t = tempfile::tempdir().unwrap();
        let args = Args {
            inputs: vec![t.path().to_path_buf()],
            json: false,
            conflicts: ConflictPolicy::KeepAll,
            plan: None,
            watch: true,
            interval: 5.0,
        };
        let text = frame(&args);
        assert!(
            text.contains("warning: ") && text.contains("no shards (*.jsonl) in this directory"),
            "{text}"
        );
    }

    #[test]
    fn a_watch_frame_shows_a_few_warnings_and_counts_the_rest() {
        let few: Vec<String> = (0..WARNINGS_SHOWN).map(|i| format!("w{i}")).collect();
        assert_eq!(frame_warnings(&few).lines().count(), WARNINGS_SHOWN);
        assert!(!frame_warnings(&few).contains("more"));
        let many: Vec<String> = (0..WARNINGS_SHOWN + 1).map(|i| format!("w{i}")).collect();
        let text = frame_warnings(&many);
        assert!(
            text.contains("... and 1 more warning (run without"),
            "{text}"
        );
        assert!(!text.contains(&format!("w{WARNINGS_SHOWN}")), "{text}");
    }

    #[test]
    fn durations_read_as_hours_and_minutes() {
        assert_eq!(duration(0.0), "0m");
        assert_eq!(duration(0.5), "30m");
        assert_eq!(duration(2.0 + 5.0 / 60.0), "2h 05m");
    }
}
