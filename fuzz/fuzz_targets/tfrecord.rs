#![no_main]
//! `flowret::fuzz::tfrecord` under libFuzzer.
libfuzzer_sys::fuzz_target!(|data: &[u8]| flowret::fuzz::tfrecord(data));
