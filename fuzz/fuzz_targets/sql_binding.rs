#![no_main]
//! `flowret::fuzz::sql_binding` under libFuzzer.
libfuzzer_sys::fuzz_target!(|data: &[u8]| flowret::fuzz::sql_binding(data));
