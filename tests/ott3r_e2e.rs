//! The `ott3r` command line, built inside the test package so end-to-end tests can run it:
//! the same code as `stages/src/main.rs`, allocator included.

#[global_allocator]
static ALLOC: ott3r_nn::alloc::ReuseLarge = ott3r_nn::alloc::ReuseLarge;

fn main() -> std::process::ExitCode {
    ott3r_stages::main()
}
