//! What the repository itself must keep true, as one test binary: the
//! layering (`layering.rs`) and the references between its files
//! (`references.rs`).

mod layering;
mod references;
