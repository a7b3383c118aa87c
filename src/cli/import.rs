//! `wrizz import` (stub: replaced by its issue's work).

/// Arguments of `wrizz import`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz import` is not implemented yet")
}
