//! `vo export-trajectory`.

/// Arguments of `vo export-trajectory`.
#[derive(clap::Args, Debug)]
pub struct Args {}

/// Runs `vo export-trajectory`.
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!("export-trajectory is being built")
}
