//! A golden root without `pi3_tiny/` must make the golden tests fail loudly, never skip.
//! (Own test binary: it changes `OTT3R_GOLDEN`, which other tests read.)

mod common;

#[test]
fn missing_golden_dir_panics_naming_the_path() {
    std::env::set_var("OTT3R_GOLDEN", "/nonexistent-golden-root");
    assert_eq!(
        ott3r_nn::golden_root(),
        std::path::PathBuf::from("/nonexistent-golden-root")
    );
    let err = std::panic::catch_unwind(common::tiny_dir).expect_err("must panic");
    let msg = err
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| err.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_default();
    assert!(msg.contains("/nonexistent-golden-root/pi3_tiny"), "{msg}");
}
