#![no_main]
//! `flowret::fuzz::rlds_example` under libFuzzer.
libfuzzer_sys::fuzz_target!(|data: &[u8]| flowret::fuzz::rlds_example(data));
