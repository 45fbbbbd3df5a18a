//! Seeker's data layer: robomimic HDF5 datasets, training windows, normalizers and the
//! image operations the paper uses (crops, resizes, ImageNet normalisation, Random Overlay),
//! the camera geometry and episode stages the datasets record, and the ROI file format.
//!
//! Data flows one way through the project (dataset → features → Seeker → ROI → policy →
//! simulator); this crate is the first step and depends on no other Seeker crate.

pub mod array;
pub mod atomic;
pub mod camera;
pub mod error;
mod h5;
pub mod image;
pub mod inspect;
pub mod key_map;
pub mod keyframe_rule;
pub mod lerobot;
pub mod loader;
pub mod mirror;
pub mod normalize;
pub mod pointcloud;
pub mod reference;
pub mod robomimic;
pub mod roi_file;
pub mod rotation;
pub mod stage;
pub mod stage_rule;
pub mod window;
pub mod writer;

pub use array::{Dtype, Element, ReadPath, StoredArray};
pub use camera::Camera;
pub use error::{DataError, Result};
pub use h5::report_crashes as report_hdf5_crashes;
pub use inspect::{inspect, Inspection};
pub use loader::{Window, WindowReader};
pub use normalize::{MinMaxNormalizer, Normalizers};
pub use robomimic::{Dataset, DemoInfo, KeyKind};
pub use roi_file::{Provenance, RoiDemo, RoiFile, RoiWriter};
pub use stage::Stage;
pub use window::{WindowConfig, WindowIndex, WindowSampler};
pub use writer::{Compression, DatasetWriter, KeyTarget, KeyWriter, WriteOptions};
