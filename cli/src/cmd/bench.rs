//! `vo bench`.

/// Arguments of `vo bench`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `vo bench`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("bench is being built")
}
