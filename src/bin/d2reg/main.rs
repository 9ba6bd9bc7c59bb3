//! The `d2reg` command line.
fn main() {}
