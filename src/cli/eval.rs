//! `wrizz eval` (stub: replaced by its issue's work).

/// Arguments of `wrizz eval`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz eval` is not implemented yet")
}
