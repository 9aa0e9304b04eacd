#![no_main]
//! `flowret::fuzz::pipeline` under libFuzzer.
libfuzzer_sys::fuzz_target!(|data: &[u8]| flowret::fuzz::pipeline(data));
