//! The `ott3r` binary: the engine's command line with every OTT3R stage kind registered.

// Large tensor buffers are kept and reused instead of mapped and zeroed afresh for every op
// (1.27x on a pi3 pass on the CPU; see `ott3r_nn::alloc`). `OTT3R_ALLOC=system` turns it off.
#[global_allocator]
static ALLOC: ott3r_nn::alloc::ReuseLarge = ott3r_nn::alloc::ReuseLarge;

fn main() -> std::process::ExitCode {
    if std::env::var_os("OTT3R_ALLOC").is_some_and(|v| v == "system") {
        // Nothing large is allocated before main, so this cannot be refused.
        ott3r_nn::alloc::disable();
    }
    ott3r_stages::main()
}
