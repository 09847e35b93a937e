fn main() -> std::process::ExitCode {
    isac_uav::cli::main()
}
