//! `vo train`.

/// Arguments of `vo train`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `vo train`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("train is being built")
}
