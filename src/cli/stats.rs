//! `wrizz stats` (stub: replaced by its issue's work).

/// Arguments of `wrizz stats`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz stats` is not implemented yet")
}
