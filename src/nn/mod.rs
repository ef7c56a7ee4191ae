//! Numeric building blocks the networks run on, and the checkpoint reader their weights come
//! through: fast channels-last CPU kernels for inference ([`kernels`]), convolutions and
//! batch-norm that can be trained through in candle on CPU ([`conv`], [`norm`]), matrix
//! products and fused passes for training a transformer without a graph ([`dense`]), an AdamW
//! whose state a checkpoint can hold ([`adamw`]), and PyTorch's legacy serialisation read
//! without Python ([`torch_legacy`]). Nothing here knows about UAVs, maps or datasets.

pub mod adamw;
pub mod conv;
pub mod dense;
pub mod kernels;
pub mod norm;
pub mod torch_legacy;
