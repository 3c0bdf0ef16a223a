//! gpcr-models, the model layer: Match-ControlNet (SD 1.5 + a depth ControlNet on one coupled
//! canvas, in candle: `generate`), and image features lifted onto the points and fused with the
//! geometric descriptors (`features`: colour, keypoints, DINOv2, ALIKE, XFeat, SD decoder
//! features), both on the CPU kernels they share (`kernels`: convolution, linear, attention,
//! elementwise math, written for candle's CPU hot paths).
//! It sits on `gpcr-geometry` and knows nothing about jobs or HTTP.

pub mod device;
pub mod features;
pub mod generate;
pub mod kernels;

// The geometry layer's modules under their usual names, so paths inside this crate read the
// same as in the layer below.
use gpcr_geometry::{Error, Result, camera, cloud, error, register};
