//! `wrizz synth` (stub: replaced by its issue's work).

/// Arguments of `wrizz synth`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz synth` is not implemented yet")
}
