//! End-to-end tests and the load client of mambatalk-rs. The end-to-end suites arrive with the
//! server; this crate exists so the workspace layout is final from the start.
