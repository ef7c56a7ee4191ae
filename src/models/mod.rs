//! The networks: the pretrained MobileNetV2 backbone (on [`crate::nn`]'s fast kernels, with
//! its stock-candle twin for comparison), MobileNetV3-Small (the paper's backbone, no
//! pretrained weights here), the angle-robust navigator with its ablations (and the same
//! network on packed weights with hand-written gradients, [`head`], which trains it), the classification
//! reference head ([`classifier`]), and the saved form
//! of a trained navigator ([`saved`]). Training them is [`crate::train`]'s; flying them is
//! [`crate::adapter`]'s.

pub mod angle_robust;
pub mod backbone;
pub mod classifier;
pub mod head;
pub mod mobilenet_v2;
pub mod mobilenet_v3_small;
pub mod saved;
