//! The camera of a simulator frame. The geometry (projection, unprojection, pixel boxes) is
//! `seeker_data::camera`, shared with everything that reads the datasets; this module only
//! turns the protocol's [`CameraFrame`] into a [`Camera`].

pub use seeker_data::camera::{Camera, NO_BOX};

use crate::protocol::CameraFrame;

impl From<&CameraFrame> for Camera {
    fn from(frame: &CameraFrame) -> Camera {
        Camera {
            k: frame.intrinsics,
            world_from_camera: frame.world_from_camera,
            width: frame.width,
            height: frame.height,
        }
    }
}
