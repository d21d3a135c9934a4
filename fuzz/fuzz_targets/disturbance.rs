//! Any `--disturbance` text: refused, or a spec whose printed form parses back to it
//! (a falsifier's case replays from its text).
#![no_main]
use cbfd_core::disturbance::DisturbanceSpec;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(spec) = text.parse::<DisturbanceSpec>() else {
        return;
    };
    let again: DisturbanceSpec = spec.to_string().parse().expect("printed specs parse");
    assert_eq!(again, spec);
});
