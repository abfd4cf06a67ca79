//! Kernels of the S2S-MVS network (MODEL.md §5), each tested against
//! `s2smvs_reference::network` on awkward sizes.

pub mod attention;
pub mod convolution;
pub mod elementwise;
pub mod layout;
pub mod matmul;
pub mod normalization;
pub mod pooling;
pub mod resample;
