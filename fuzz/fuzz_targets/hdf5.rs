#![no_main]
//! `flowret::fuzz::hdf5` under libFuzzer.
libfuzzer_sys::fuzz_target!(|data: &[u8]| flowret::fuzz::hdf5(data));
