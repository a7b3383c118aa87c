//! `wrizz merge` (stub: replaced by its issue's work).

/// Arguments of `wrizz merge`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz merge` is not implemented yet")
}
