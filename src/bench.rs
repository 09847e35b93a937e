//! `isac-uav bench`: placeholder.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {}
pub fn run(_a: BenchArgs) -> std::process::ExitCode { std::process::ExitCode::SUCCESS }
