//! `vo eval-depth`.

/// Arguments of `vo eval-depth`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `vo eval-depth`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("eval-depth is being built")
}
