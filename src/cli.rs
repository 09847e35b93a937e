//! The `isac-uav` command line: `solve`, `preset`, `serve`, `openapi`, `bench`.

use std::io::Read;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::model::{self, ScenarioError};
use crate::solver::{self, Control, ReportOptions};

#[derive(Debug, Parser)]
#[command(name = "isac-uav", version, about = "Secure ISAC-UAV trajectory and beamforming optimisation")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Solve a scenario and print the result JSON (MODEL.md §6) on stdout.
    Solve {
        /// Scenario file, `-` for stdin; omitted: the paper preset.
        file: Option<String>,
        /// Indent the JSON.
        #[arg(long)]
        pretty: bool,
        /// Include per-slot channel vectors h_d, h_e, h_r.
        #[arg(long)]
        channels: bool,
    },
    /// Print the fully expanded paper preset.
    Preset,
    /// Run the HTTP service.
    Serve(crate::service::ServeArgs),
    /// Print the OpenAPI document.
    Openapi,
    /// Time the solver on the benchmark scenarios and print a table.
    Bench(crate::bench::BenchArgs),
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Solve { file, pretty, channels } => solve_command(file.as_deref(), pretty, channels),
        Command::Preset => {
            print_json(&model::paper_preset(), true);
            ExitCode::SUCCESS
        }
        Command::Serve(args) => crate::service::run_serve(args),
        Command::Openapi => {
            println!("{}", crate::service::openapi_json());
            ExitCode::SUCCESS
        }
        Command::Bench(args) => crate::bench::run(args),
    }
}

fn print_json<T: serde::Serialize>(value: &T, pretty: bool) {
    let text = if pretty { serde_json::to_string_pretty(value) } else { serde_json::to_string(value) };
    println!("{}", text.expect("result serialises"));
}

fn read_input(file: Option<&str>) -> Result<String, String> {
    match file {
        None => Ok("{}".to_string()),
        Some("-") => {
            let mut s = String::new();
            std::io::stdin().read_to_string(&mut s).map_err(|e| format!("reading stdin: {e}"))?;
            Ok(s)
        }
        Some(path) => std::fs::read_to_string(path).map_err(|e| format!("reading {path}: {e}")),
    }
}

fn solve_command(file: Option<&str>, pretty: bool, channels: bool) -> ExitCode {
    let text = match read_input(file) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let scenario = match model::parse_scenario(&text) {
        Ok(s) => s,
        Err(ScenarioError::Malformed(m)) => {
            eprintln!("error: malformed JSON: {m}");
            return ExitCode::from(2);
        }
        Err(ScenarioError::Invalid(errors)) => {
            eprintln!("error: invalid scenario ({} problem{}):", errors.len(), if errors.len() == 1 { "" } else { "s" });
            for e in errors {
                eprintln!("  {e}");
            }
            return ExitCode::from(2);
        }
    };
    let control = Control::new(scenario.solver.time_limit_s);
    let result = solver::solve(&scenario, &control, &mut solver::NoObserver, ReportOptions { include_channels: channels });
    print_json(&result, pretty);
    ExitCode::SUCCESS
}
