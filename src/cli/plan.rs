//! `wrizz plan` (stub: replaced by its issue's work).

/// Arguments of `wrizz plan`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz plan` is not implemented yet")
}
