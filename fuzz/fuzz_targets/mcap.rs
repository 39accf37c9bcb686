#![no_main]
//! `ptpdata_ingest::fuzz_entry::mcap` under libFuzzer (see that function for the input layout).
libfuzzer_sys::fuzz_target!(|data: &[u8]| ptpdata_ingest::fuzz_entry::mcap(data));
