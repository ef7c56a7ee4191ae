//! Neural networks: the pretrained MobileNetV2 backbone (its weights read from PyTorch's
//! legacy format) with fast CPU kernels of our own and its stock-candle twin for comparison,
//! MobileNetV3-Small (the paper's backbone, no pretrained weights here), the angle-robust
//! navigator, its feature cache and its training.

pub mod angle_robust;
pub mod backbone;
pub mod conv;
pub mod features;
pub mod homing;
pub mod kernels;
pub mod mobilenet_v2;
pub mod mobilenet_v3_small;
pub mod rollouts;
pub mod torch_legacy;
pub mod train;
