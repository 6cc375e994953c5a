fn main() -> std::process::ExitCode {
    pipeline::cli::main_with(fluoro_stages::registry(), std::env::args_os())
}
