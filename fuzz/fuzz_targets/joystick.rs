#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    fastrlap_fuzz::joystick(data);
});
