//! `wrizz label` (stub: replaced by its issue's work).

/// Arguments of `wrizz label`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz label` is not implemented yet")
}
