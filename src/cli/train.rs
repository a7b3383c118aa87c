//! `wrizz train` (stub: replaced by its issue's work).

/// Arguments of `wrizz train`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz train` is not implemented yet")
}
