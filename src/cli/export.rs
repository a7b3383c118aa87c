//! `wrizz export` (stub: replaced by its issue's work).

/// Arguments of `wrizz export`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz export` is not implemented yet")
}
