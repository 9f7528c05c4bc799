//! The `ott3r` binary: the engine's command line with every OTT3R stage kind registered.

// Large tensor buffers are kept and reused instead of mapped and zeroed afresh for every op
// (1.27x on a pi3 pass on the CPU; see `ott3r_nn::alloc`). `OTT3R_ALLOC=system` turns it off (`reuse`, the default, keeps it).
#[global_allocator]
static ALLOC: ott3r_nn::alloc::ReuseLarge = ott3r_nn::alloc::ReuseLarge;

fn main() -> std::process::ExitCode {
    match std::env::var("OTT3R_ALLOC").as_deref() {
        Err(std::env::VarError::NotPresent) | Ok("" | "reuse") => {}
        // Nothing large is allocated before main, so this cannot be refused.
        Ok("system") => {
            ott3r_nn::alloc::disable();
        }
        Ok(other) => {
            eprintln!("error: OTT3R_ALLOC=`{other}`: expected `system` or `reuse`");
            return std::process::ExitCode::from(2);
        }
        Err(e) => {
            eprintln!("error: OTT3R_ALLOC: {e}");
            return std::process::ExitCode::from(2);
        }
    }
    ott3r_stages::main()
}
