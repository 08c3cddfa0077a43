//! The training-free navigation-heads method (crate under construction: see issue 3).
