//! (crate under construction in this commit)
