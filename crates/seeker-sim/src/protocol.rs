//! The wire protocol between `seeker` and `sim/server.py`.
//!
//! A frame is a 4-byte little-endian length and that many bytes of msgpack. Requests are
//! maps with a `cmd` key; replies carry `ok` and either the result fields or `error`.
//! Images are raw bytes (uint8 HWC, upright), depth raw little-endian uint16 millimetres.

use std::collections::BTreeMap;
use std::io::{Read, Write};

use serde::{Deserialize, Serialize};

use crate::error::{Result, SimError};

/// Largest frame either side accepts (two 512×512 cameras with depth fit many times over).
pub const MAX_FRAME: usize = 256 << 20;

/// What the client asks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "snake_case")]
pub enum Request {
    /// Creates the environment (Panda, OSC_POSE, 20 Hz).
    Make {
        task: String,
        seed: Option<u64>,
        cameras: Vec<String>,
        image_size: u32,
        depth: bool,
        /// Side of the square depth image when it differs from `image_size` (DP3's 84);
        /// `None` renders depth at the image's size.
        #[serde(default)]
        depth_size: Option<u32>,
        /// Whether an offscreen renderer is created at all (rollouts without pictures
        /// are much faster).
        render: bool,
        /// OSC actions are deltas (robomimic's, the default) or, when false, absolute
        /// world-frame goals: position, axis-angle orientation, gripper.
        control_delta: bool,
    },
    Reset {
        seed: Option<u64>,
        render: bool,
    },
    /// One control step with a 7-D delta action (3 translation, 3 rotation, gripper).
    Step {
        action: Vec<f64>,
        render: bool,
    },
    /// Restores a flattened simulator state (for re-rendering saved episodes).
    SetState {
        state: Vec<f64>,
        render: bool,
    },
    /// Replaces the table's texture (`[height, width, 3]` uint8, fitted to the model's
    /// texture), kept over resets; `rgb: None` keeps the model's own from the next rebuild.
    SetTableTexture {
        #[serde(with = "serde_bytes")]
        rgb: Option<Vec<u8>>,
        height: usize,
        width: usize,
    },
    Ping,
    Close,
}

impl Request {
    pub fn name(&self) -> &'static str {
        match self {
            Request::Make { .. } => "make",
            Request::Reset { .. } => "reset",
            Request::Step { .. } => "step",
            Request::SetState { .. } => "set_state",
            Request::SetTableTexture { .. } => "set_table_texture",
            Request::Ping => "ping",
            Request::Close => "close",
        }
    }
}

/// The reply to `make`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvInfo {
    pub action_dim: usize,
    /// Objects whose poses and points every observation carries (`cube`, `cubeA`, `peg`, …).
    pub objects: Vec<String>,
    pub cameras: Vec<String>,
    pub image_size: u32,
    /// robosuite's environment name, for `env_args`.
    pub env_name: String,
    pub env_kwargs: serde_json::Value,
}

/// One object's ground truth, in the world frame (metres, quaternions xyzw).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ObjectState {
    pub pos: [f64; 3],
    pub quat: [f64; 4],
    /// Corners of the boxes of the object's geoms, for its pixel box.
    pub points: Vec<[f64; 3]>,
    /// Named sites (`handle` of the square nut).
    #[serde(default)]
    pub sites: BTreeMap<String, [f64; 3]>,
}

/// One camera's picture and calibration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraFrame {
    pub height: usize,
    pub width: usize,
    /// `[height, width, 3]` uint8, row 0 at the top.
    #[serde(with = "serde_bytes")]
    pub image: Vec<u8>,
    /// `[depth_height, depth_width]` little-endian uint16 millimetres, when depth was asked
    /// for.
    #[serde(default, with = "serde_bytes")]
    pub depth_mm: Option<Vec<u8>>,
    /// The depth image's size when it differs from the colour image's (absent: the same).
    #[serde(default)]
    pub depth_height: Option<usize>,
    #[serde(default)]
    pub depth_width: Option<usize>,
    /// Row-major 3×3 pinhole matrix K (pixels).
    pub intrinsics: [f64; 9],
    /// Row-major 4×4 camera pose in the world (OpenCV axes: x right, y down, z forward).
    pub world_from_camera: [f64; 16],
}

/// The reply to `reset`, `step` and `set_state`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    pub eef_pos: [f64; 3],
    pub eef_quat: [f64; 4],
    pub gripper_qpos: Vec<f64>,
    /// The arm's joint positions (rad) and velocities (rad/s); empty from a server that
    /// predates them.
    #[serde(default)]
    pub joint_pos: Vec<f64>,
    #[serde(default)]
    pub joint_vel: Vec<f64>,
    /// The flattened MuJoCo state (time, qpos, qvel).
    pub state: Vec<f64>,
    pub success: bool,
    pub objects: BTreeMap<String, ObjectState>,
    #[serde(default)]
    pub cameras: BTreeMap<String, CameraFrame>,
    #[serde(default)]
    pub reward: Option<f64>,
    /// After a step: the OSC controller's goal, world-frame position (3) and axis-angle
    /// orientation (3), i.e. the absolute form of the action just taken.
    #[serde(default)]
    pub goal: Option<Vec<f64>>,
}

impl Observation {
    pub fn object(&self, name: &str) -> Result<&ObjectState> {
        self.objects.get(name).ok_or_else(|| {
            SimError::Protocol(format!(
                "observation has no object `{name}` (has: {})",
                self.objects.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }
}

#[derive(Deserialize)]
struct Envelope {
    ok: bool,
    #[serde(default)]
    error: Option<String>,
}

/// Writes one frame.
pub fn write_frame<W: Write, T: Serialize>(w: &mut W, msg: &T) -> Result<()> {
    let body =
        rmp_serde::to_vec_named(msg).map_err(|e| SimError::Protocol(format!("encode: {e}")))?;
    if body.len() > MAX_FRAME {
        return Err(SimError::Protocol(format!(
            "frame of {} bytes is over the limit",
            body.len()
        )));
    }
    w.write_all(&(body.len() as u32).to_le_bytes())?;
    w.write_all(&body)?;
    w.flush()?;
    Ok(())
}

/// Reads one frame's bytes; `Ok(None)` on a clean end of stream before a frame starts.
pub fn read_frame<R: Read>(r: &mut R) -> Result<Option<Vec<u8>>> {
    let mut head = [0u8; 4];
    match r.read_exact(&mut head) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e.into()),
    }
    let n = u32::from_le_bytes(head) as usize;
    if n > MAX_FRAME {
        return Err(SimError::Protocol(format!(
            "frame announces {n} bytes, over the {MAX_FRAME}-byte limit (not a Seeker sim server?)"
        )));
    }
    let mut body = vec![0u8; n];
    r.read_exact(&mut body)
        .map_err(|e| SimError::Protocol(format!("frame cut short after its header ({e})")))?;
    Ok(Some(body))
}

/// Decodes a reply: the server's own error becomes [`SimError::Server`].
pub fn decode_reply<T: for<'de> Deserialize<'de>>(cmd: &str, body: &[u8]) -> Result<T> {
    let env: Envelope = rmp_serde::from_slice(body).map_err(|e| {
        SimError::Protocol(format!(
            "reply to {cmd} is not a msgpack map with `ok` ({e})"
        ))
    })?;
    if !env.ok {
        return Err(SimError::Server {
            cmd: cmd.to_string(),
            message: env.error.unwrap_or_else(|| "no message".into()),
        });
    }
    rmp_serde::from_slice(body).map_err(|e| SimError::Protocol(format!("reply to {cmd}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_round_trip_with_a_cmd_tag() {
        let req = Request::Step {
            action: vec![0.1; 7],
            render: true,
        };
        let mut buf = Vec::new();
        write_frame(&mut buf, &req).unwrap();
        assert_eq!(
            u32::from_le_bytes(buf[..4].try_into().unwrap()) as usize,
            buf.len() - 4
        );
        let body = read_frame(&mut buf.as_slice()).unwrap().unwrap();
        let v: serde_json::Value = rmp_serde::from_slice(&body).unwrap();
        assert_eq!(v["cmd"], "step");
        assert_eq!(v["render"], true);
        let back: Request = rmp_serde::from_slice(&body).unwrap();
        assert_eq!(back, req);
    }

    #[test]
    fn bad_frames_are_errors() {
        // A header that announces far too much: refused before allocating.
        let mut huge = (u32::MAX).to_le_bytes().to_vec();
        huge.extend_from_slice(b"xx");
        assert!(read_frame(&mut huge.as_slice())
            .unwrap_err()
            .to_string()
            .contains("over the"));
        // A body shorter than announced.
        let mut cut = 10u32.to_le_bytes().to_vec();
        cut.extend_from_slice(b"abc");
        assert!(read_frame(&mut cut.as_slice())
            .unwrap_err()
            .to_string()
            .contains("cut short"));
        // Nothing at all: a clean end.
        assert!(read_frame(&mut [].as_slice()).unwrap().is_none());
        // Not msgpack, and a server-side error.
        assert!(decode_reply::<EnvInfo>("make", b"\xc1").is_err());
        let err_body = rmp_serde::to_vec_named(
            &serde_json::json!({"ok": false, "error": "ValueError: unknown task"}),
        )
        .unwrap();
        let e = decode_reply::<EnvInfo>("make", &err_body)
            .unwrap_err()
            .to_string();
        assert!(e.contains("make") && e.contains("unknown task"), "{e}");
    }
}
