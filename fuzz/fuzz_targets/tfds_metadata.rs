#![no_main]
//! `flowret::fuzz::tfds_metadata` under libFuzzer.
libfuzzer_sys::fuzz_target!(|data: &[u8]| flowret::fuzz::tfds_metadata(data));
