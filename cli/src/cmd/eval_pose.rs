//! `vo eval-pose`.

/// Arguments of `vo eval-pose`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `vo eval-pose`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("eval-pose is being built")
}
