//! `vo infer`.

/// Arguments of `vo infer`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `vo infer`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("infer is being built")
}
