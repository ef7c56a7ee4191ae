//! Neural networks: the pretrained MobileNetV2 backbone (its weights read from PyTorch's
//! legacy format) with fast CPU kernels of our own, and its stock-candle twin for comparison.

pub mod angle_robust;
pub mod features;
pub mod kernels;
pub mod mobilenet_v2;
pub mod torch_legacy;
pub mod train;
