//! Robust estimation of a rigid transform from putative correspondences.
//!
//! Input everywhere: two equally long slices, `src[i]` putatively matching `tgt[i]`.
//! (Being written: see the module's owner.)
