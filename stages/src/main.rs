//! The `ott3r` binary: the engine's command line with every OTT3R stage kind registered.

fn main() -> std::process::ExitCode {
    ott3r_stages::main()
}
