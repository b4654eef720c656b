//! Perceptual metrics with pretrained networks: LPIPS (AlexNet, v0.1 heads) per frame and FVD
//! (I3D Kinetics-400 features, Fréchet distance) per evaluation run. Both need weights that
//! `mmsim weights` converts from PyPI packages; nothing is downloaded at run time.

pub mod frechet;
pub mod i3d;
pub mod lpips;
pub mod resize;
pub mod weights;

pub use frechet::frechet_distance;
pub use i3d::I3d;
pub use lpips::Lpips;
