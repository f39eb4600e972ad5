//! `vo synth`.

/// Arguments of `vo synth`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `vo synth`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("synth is being built")
}
