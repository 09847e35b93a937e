//! HTTP service (issue 3). Placeholder until the service lands.

/// Arguments of `isac-uav serve`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "ISAC_UAV_ADDR", default_value = "127.0.0.1:8080")]
    pub addr: String,
}

/// Run the server until SIGINT/SIGTERM.
pub fn run_serve(_args: ServeArgs) -> std::process::ExitCode {
    eprintln!("serve: not available yet");
    std::process::ExitCode::from(1)
}

/// The OpenAPI document as pretty JSON.
pub fn openapi_json() -> String {
    "{}".to_string()
}
