//! `wrizz demo` (stub: replaced by its issue's work).

/// Arguments of `wrizz demo`.
#[derive(clap::Args, Debug)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("`wrizz demo` is not implemented yet")
}
