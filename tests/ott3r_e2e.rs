//! The `ott3r` command line, built inside the test package so end-to-end tests can run it.
fn main() -> std::process::ExitCode {
    ott3r_stages::main()
}
