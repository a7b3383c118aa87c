//! `wrizz predict` (stub: replaced by its issue's work).

/// Arguments of `wrizz predict`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz predict` is not implemented yet")
}
