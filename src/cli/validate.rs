//! `wrizz validate` (stub: replaced by its issue's work).

/// Arguments of `wrizz validate`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz validate` is not implemented yet")
}
