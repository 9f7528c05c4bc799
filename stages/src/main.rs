//! The `ott3r` binary: the engine's command line with every OTT3R stage kind registered.

// Large tensor buffers are kept and reused instead of mapped and zeroed afresh for every op
// (1.32x on a pi3 pass on the CPU; see `ott3r_nn::alloc`). `OTT3R_ALLOC=system` turns it off (`reuse`, the default, keeps it).
#[global_allocator]
static ALLOC: ott3r_nn::alloc::ReuseLarge = ott3r_nn::alloc::ReuseLarge;

fn main() -> std::process::ExitCode {
    ott3r_stages::main()
}
