#![no_main]
//! `flowret::fuzz::parquet_vectors` under libFuzzer.
libfuzzer_sys::fuzz_target!(|data: &[u8]| flowret::fuzz::parquet_vectors(data));
