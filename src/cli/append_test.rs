//! `wrizz __append-test` (hidden): appends labels to a new shard as fast as it can, printing
//! each record once `append` has returned (fsynced). The shard kill test SIGKILLs it at random
//! moments and checks that every printed record is in the shard.

use anyhow::Result;
use std::io::Write;
use std::path::PathBuf;

use crate::labels::format::{
    now_utc, Answer, Endpoint, Ordinal, PairId, PairKind, PairLabel, Point, Record, Retraction,
};
use crate::labels::shard::ShardWriter;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Directory to create the shard in.
    pub dir: PathBuf,
    #[arg(long, default_value = "killtest")]
    pub annotator: String,
    /// Stop after this many records.
    #[arg(long, default_value_t = 1_000_000)]
    pub count: u64,
}

pub fn run(args: Args) -> Result<()> {
    let mut w = ShardWriter::create(&args.dir, &args.annotator)?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "shard {}", w.path().display())?;
    out.flush()?;
    let ep = |x: u32, y: u32| Endpoint {
        image: "kill.png".into(),
        x,
        y,
        w: 1000,
        h: 1000,
        fp: "sha256:00".into(),
    };
    let mut last: Option<PairId> = None;
    for i in 0..args.count {
        let (x, y) = ((i % 1000) as u32, ((i / 1000) % 1000) as u32);
        // Every fifth record undoes the one before, so retractions are exercised too.
        let record = match (&last, i % 5 == 4) {
            (Some(p), true) => Record::Retract(Retraction {
                pair: p.clone(),
                annotator: args.annotator.clone(),
                time: now_utc(),
            }),
            _ => {
                let pair = PairId::of(
                    "kill.png",
                    Point::new(x, y),
                    "kill.png",
                    Point::new(999, 999),
                );
                Record::Label(PairLabel {
                    pair,
                    kind: PairKind::Intra,
                    a: ep(x, y),
                    b: ep(999, 999),
                    answer: Answer::Ordinal(Ordinal::from_t((i % 3) as i8 - 1).expect("-1..=1")),
                    annotator: args.annotator.clone(),
                    time: now_utc(),
                    shown_ms: i,
                })
            }
        };
        w.append(&record)?;
        match &record {
            Record::Label(l) => {
                writeln!(out, "L {}", l.pair)?;
                last = Some(l.pair.clone());
            }
            Record::Retract(r) => {
                writeln!(out, "R {}", r.pair)?;
                last = None;
            }
        }
        out.flush()?;
    }
    Ok(())
}
