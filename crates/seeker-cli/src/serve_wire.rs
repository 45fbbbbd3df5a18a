//! The wire format of `seeker serve`. A request body is one safetensors file: the tensors are
//! named by their robomimic observation keys without `obs/` (`agentview_image` uint8
//! `[H, W, 3]`, `robot0_eef_pos` `[3]`, `robot0_eef_quat` `[4]`, `robot0_gripper_qpos` `[2]`,
//! float32 or float64), and its metadata carries `task` (and optionally `embodiment`). A
//! policy request may give its observation history with a leading time axis (`[T, …]`, oldest
//! first). A reply is JSON.
//!
//! Why safetensors: a robot stack already has it (`safetensors.numpy.save(dict)` in Python,
//! the `safetensors` crate in Rust), it is self-describing (every tensor's dtype and shape,
//! checked here before a byte is used), it carries raw pixels without an image codec, and it
//! needs no schema compiler on either side.

use std::collections::{BTreeMap, HashMap};

use seeker_data::image::Image;
use seeker_model::proprio::{
    embodiment_one_hot, RawProprio, EEF_POS, EEF_QUAT, EMBODIMENTS, GRIPPER,
};
use seeker_sim::{CameraFrame, Observation};

/// The largest image side a request may carry.
pub const MAX_SIDE: usize = 4096;
/// The smallest: the centre view's crop must cover a few cells.
pub const MIN_SIDE: usize = 32;

/// What requests must contain, from the loaded models.
#[derive(Debug, Clone)]
pub struct Schema {
    /// The Seeker's camera (its image key is `<camera>_image`).
    pub camera: String,
    /// The Seeker reads the eef quaternion.
    pub needs_quat: bool,
    /// The Seeker's tasks: (task string, env name).
    pub tasks: Vec<(String, Option<String>)>,
    /// The policy, when one is loaded.
    pub policy: Option<PolicySchema>,
}

#[derive(Debug, Clone)]
pub struct PolicySchema {
    /// The two cameras the policy reads.
    pub cameras: [String; 2],
    /// At most this many observations per request.
    pub history: usize,
    /// The task the policy was trained on (its name and description).
    pub task: (String, String),
}

/// Which reply a request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endpoint {
    /// The Seeker's box and mask of one frame.
    Roi,
    /// The policy's next action chunk.
    Act,
}

/// One observation of a request.
#[derive(Debug, Clone)]
pub struct Frame {
    pub images: BTreeMap<String, Image<u8>>,
    pub eef_pos: [f32; 3],
    pub eef_quat: Option<[f32; 4]>,
    pub gripper: Vec<f32>,
}

/// A decoded, checked request.
#[derive(Debug, Clone)]
pub struct Request {
    pub endpoint: Endpoint,
    /// The Seeker task it resolved to (an entry of [`Schema::tasks`]).
    pub task: String,
    /// The embodiment one-hot ([`EMBODIMENTS`]).
    pub one_hot: [f32; 2],
    /// Oldest first; one for [`Endpoint::Roi`].
    pub frames: Vec<Frame>,
}

impl Request {
    /// The Seeker's raw proprioception of the last frame.
    pub fn proprio(&self) -> RawProprio {
        let f = self.frames.last().expect("a request has a frame");
        RawProprio {
            eef_pos: f.eef_pos.to_vec(),
            eef_quat: f.eef_quat.map(|q| q.to_vec()).unwrap_or_default(),
            fingers: f.gripper.clone(),
            one_hot: self.one_hot,
        }
    }

    /// The frames as the simulator's observations, which the policy reads.
    pub fn observations(&self) -> Vec<Observation> {
        self.frames
            .iter()
            .map(|f| Observation {
                eef_pos: f.eef_pos.map(f64::from),
                eef_quat: f.eef_quat.unwrap_or([0.0; 4]).map(f64::from),
                gripper_qpos: f.gripper.iter().map(|&g| f64::from(g)).collect(),
                joint_pos: Vec::new(),
                joint_vel: Vec::new(),
                state: Vec::new(),
                success: false,
                objects: BTreeMap::new(),
                cameras: f
                    .images
                    .iter()
                    .map(|(cam, im)| {
                        (
                            cam.clone(),
                            CameraFrame {
                                height: im.height(),
                                width: im.width(),
                                image: im.data().to_vec(),
                                depth_mm: None,
                                depth_height: None,
                                depth_width: None,
                                intrinsics: [0.0; 9],
                                world_from_camera: [0.0; 16],
                            },
                        )
                    })
                    .collect(),
                reward: None,
                goal: None,
            })
            .collect()
    }
}

fn key(obs_key: &str) -> &str {
    obs_key.strip_prefix("obs/").unwrap_or(obs_key)
}

/// Decodes and checks a request body for `endpoint`; the error is one line naming the key and
/// what was expected.
pub fn decode(body: &[u8], endpoint: Endpoint, schema: &Schema) -> Result<Request, String> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(body)
        .map_err(|e| format!("body: not a safetensors file ({e})"))?;
    let st = safetensors::SafeTensors::deserialize(body)
        .map_err(|e| format!("body: not a safetensors file ({e})"))?;
    let empty = HashMap::new();
    let meta = meta.metadata().as_ref().unwrap_or(&empty);
    let (cameras, history): (Vec<&str>, usize) = match endpoint {
        Endpoint::Roi => (vec![schema.camera.as_str()], 1),
        Endpoint::Act => {
            let p = schema
                .policy
                .as_ref()
                .ok_or("/act: the server holds no policy (start it with --policy)")?;
            (p.cameras.iter().map(String::as_str).collect(), p.history)
        }
    };
    let task = resolve_task(meta.get("task").map(String::as_str), endpoint, schema)?;
    let one_hot = match meta.get("embodiment") {
        None => [1.0, 0.0],
        Some(e) => embodiment_one_hot(e).ok_or_else(|| {
            format!(
                "metadata embodiment: `{e}`, expected one of {}",
                EMBODIMENTS.join(", ")
            )
        })?,
    };
    // The time axis: from the first camera, checked against every other tensor.
    let first = format!("{}_image", cameras[0]);
    let t = {
        let v = tensor(&st, &first)?;
        match v.shape().len() {
            3 => None,
            4 => Some(v.shape()[0]),
            _ => {
                return Err(format!(
                    "{first}: shape {:?}, expected [H, W, 3] or [T, H, W, 3]",
                    v.shape()
                ))
            }
        }
    };
    let frames = t.unwrap_or(1);
    if frames == 0 || frames > history {
        return Err(format!(
            "{first}: {frames} observations, expected 1..={history} for {}",
            match endpoint {
                Endpoint::Roi => "/roi",
                Endpoint::Act => "/act",
            }
        ));
    }
    let mut images: Vec<BTreeMap<String, Image<u8>>> = vec![BTreeMap::new(); frames];
    for cam in &cameras {
        let name = format!("{cam}_image");
        let v = tensor(&st, &name)?;
        if v.dtype() != safetensors::Dtype::U8 {
            return Err(format!("{name}: dtype {:?}, expected U8", v.dtype()));
        }
        let shape = v.shape();
        let (lead, hwc) = shape.split_at(shape.len().saturating_sub(3));
        let ok = lead == t.as_slice()
            && hwc.len() == 3
            && hwc[2] == 3
            && (MIN_SIDE..=MAX_SIDE).contains(&hwc[0])
            && (MIN_SIDE..=MAX_SIDE).contains(&hwc[1]);
        if !ok {
            return Err(format!(
                "{name}: shape {shape:?}, expected {}[H, W, 3] with {MIN_SIDE} <= H, W <= {MAX_SIDE}",
                t.map(|t| format!("[{t}] + ")).unwrap_or_default()
            ));
        }
        let per = hwc[0] * hwc[1] * 3;
        for (i, chunk) in v.data().chunks_exact(per).enumerate() {
            let im = Image::new(hwc[0], hwc[1], 3, chunk.to_vec())
                .map_err(|e| format!("{name}: {e}"))?;
            images[i].insert(cam.to_string(), im);
        }
    }
    let pos = rows(&st, key(EEF_POS), t, Some(3))?;
    let quat = if schema.needs_quat || endpoint == Endpoint::Act {
        Some(rows(&st, key(EEF_QUAT), t, Some(4))?)
    } else {
        None
    };
    let grip = rows(&st, key(GRIPPER), t, None)?;
    let width = grip.len() / frames;
    let frames = images
        .into_iter()
        .enumerate()
        .map(|(i, images)| Frame {
            images,
            eef_pos: [pos[3 * i], pos[3 * i + 1], pos[3 * i + 2]],
            eef_quat: quat
                .as_ref()
                .map(|q| [q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3]]),
            gripper: grip[i * width..(i + 1) * width].to_vec(),
        })
        .collect();
    Ok(Request {
        endpoint,
        task,
        one_hot,
        frames,
    })
}

fn tensor<'a>(
    st: &'a safetensors::SafeTensors<'a>,
    name: &str,
) -> Result<safetensors::tensor::TensorView<'a>, String> {
    st.tensor(name).map_err(|_| {
        let mut have = st.names();
        have.sort();
        format!("{name}: missing (the request has: {})", have.join(", "))
    })
}

/// A proprioception tensor as f32 rows: `[n]` or `[T, n]` (`n` fixed when `width` is given),
/// float32 or float64, every value finite.
fn rows(
    st: &safetensors::SafeTensors,
    name: &str,
    t: Option<usize>,
    width: Option<usize>,
) -> Result<Vec<f32>, String> {
    let v = tensor(st, name)?;
    let shape = v.shape();
    let (lead, last) = shape.split_at(shape.len().saturating_sub(1));
    let ok = lead == t.as_slice()
        && last.len() == 1
        && last[0] > 0
        && last[0] <= 64
        && width.is_none_or(|w| last[0] == w);
    if !ok {
        return Err(format!(
            "{name}: shape {shape:?}, expected {}[{}]",
            t.map(|t| format!("[{t}] + ")).unwrap_or_default(),
            width.map_or("n".to_string(), |w| w.to_string())
        ));
    }
    let out: Vec<f32> = match v.dtype() {
        safetensors::Dtype::F32 => v
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        safetensors::Dtype::F64 => v
            .data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32)
            .collect(),
        d => return Err(format!("{name}: dtype {d:?}, expected F32 or F64")),
    };
    if let Some(x) = out.iter().find(|x| !x.is_finite()) {
        return Err(format!("{name}: {x}, expected finite values"));
    }
    Ok(out)
}

fn resolve_task(
    asked: Option<&str>,
    endpoint: Endpoint,
    schema: &Schema,
) -> Result<String, String> {
    let listed = || {
        schema
            .tasks
            .iter()
            .map(|(t, _)| format!("`{t}`"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if endpoint == Endpoint::Act {
        if let (Some(a), Some(p)) = (asked, &schema.policy) {
            if a != p.task.0 && a != p.task.1 {
                return Err(format!(
                    "metadata task: `{a}`, but the policy was trained on {} (`{}`)",
                    p.task.0, p.task.1
                ));
            }
        }
    }
    let found = match asked {
        Some(a) => schema
            .tasks
            .iter()
            .find(|(t, env)| t == a || env.as_deref() == Some(a)),
        None if schema.tasks.len() == 1 => schema.tasks.first(),
        None => {
            // A policy request names its task through the policy.
            schema.policy.as_ref().and_then(|p| {
                schema
                    .tasks
                    .iter()
                    .find(|(t, env)| t == &p.task.1 || env.as_deref() == Some(p.task.0.as_str()))
            })
        }
    };
    match (found, asked) {
        (Some((t, _)), _) => Ok(t.clone()),
        (None, Some(a)) => Err(format!(
            "metadata task: `{a}`, expected one the Seeker was trained on: {}",
            listed()
        )),
        (None, None) => Err(format!(
            "metadata task: missing; the Seeker was trained on {}",
            listed()
        )),
    }
}

/// A request body for `frames` (the inverse of [`decode`], for the load generator and
/// clients written in Rust).
pub fn encode(frames: &[Frame], task: &str) -> Result<Vec<u8>, String> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let Some(first) = frames.first() else {
        return Err("no frames to encode".into());
    };
    let lead = |shape: &[usize]| -> Vec<usize> {
        if frames.len() == 1 {
            shape.to_vec()
        } else {
            [&[frames.len()][..], shape].concat()
        }
    };
    let mut buffers: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (cam, im) in &first.images {
        let data: Vec<u8> = frames
            .iter()
            .map(|f| f.images.get(cam).map(|i| i.data().to_vec()))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| format!("{cam}: not in every frame"))?
            .concat();
        buffers.push((
            format!("{cam}_image"),
            Dtype::U8,
            lead(&[im.height(), im.width(), 3]),
            data,
        ));
    }
    let f32s = |v: Vec<f32>| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    buffers.push((
        key(EEF_POS).into(),
        Dtype::F32,
        lead(&[3]),
        f32s(frames.iter().flat_map(|f| f.eef_pos).collect()),
    ));
    if first.eef_quat.is_some() {
        buffers.push((
            key(EEF_QUAT).into(),
            Dtype::F32,
            lead(&[4]),
            f32s(
                frames
                    .iter()
                    .flat_map(|f| f.eef_quat.unwrap_or([0.0; 4]))
                    .collect(),
            ),
        ));
    }
    buffers.push((
        key(GRIPPER).into(),
        Dtype::F32,
        lead(&[first.gripper.len()]),
        f32s(frames.iter().flat_map(|f| f.gripper.clone()).collect()),
    ));
    let views = buffers
        .iter()
        .map(|(n, d, s, b)| {
            TensorView::new(*d, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| format!("{n}: {e}"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta = HashMap::from([("task".to_string(), task.to_string())]);
    safetensors::serialize(views, Some(meta)).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schema() -> Schema {
        Schema {
            camera: "agentview".into(),
            needs_quat: false,
            tasks: vec![("stack the cubes".into(), Some("Stack".into()))],
            policy: None,
        }
    }

    fn frame(side: usize) -> Frame {
        let data: Vec<u8> = (0..side * side * 3).map(|i| (i % 251) as u8).collect();
        Frame {
            images: BTreeMap::from([(
                "agentview".to_string(),
                Image::new(side, side, 3, data).unwrap(),
            )]),
            eef_pos: [0.1, -0.2, 0.9],
            eef_quat: None,
            gripper: vec![0.04, -0.04],
        }
    }

    #[test]
    fn a_request_round_trips_through_the_wire_format() {
        let f = frame(64);
        let body = encode(std::slice::from_ref(&f), "Stack").unwrap();
        let r = decode(&body, Endpoint::Roi, &schema()).unwrap();
        assert_eq!(r.task, "stack the cubes");
        assert_eq!(r.frames.len(), 1);
        assert_eq!(r.frames[0].images["agentview"], f.images["agentview"]);
        assert_eq!(r.frames[0].eef_pos, f.eef_pos);
        assert_eq!(r.frames[0].gripper, f.gripper);
        assert_eq!(r.one_hot, [1.0, 0.0]);
        let p = r.proprio();
        assert_eq!(p.len(), 1);
    }

    #[test]
    fn bad_requests_are_refused_naming_the_key() {
        let s = schema();
        let refused = |body: &[u8], want: &str| {
            let e = decode(body, Endpoint::Roi, &s).unwrap_err();
            assert!(e.contains(want), "{e}");
            assert!(!e.contains('\n'), "{e}");
        };
        refused(b"not safetensors", "not a safetensors file");
        refused(
            &encode(&[frame(64)], "Lift").unwrap(),
            "metadata task: `Lift`",
        );
        refused(
            &encode(&[frame(16)], "Stack").unwrap(),
            "agentview_image: shape [16, 16, 3]",
        );
        // Two frames where /roi takes one.
        refused(
            &encode(&[frame(64), frame(64)], "Stack").unwrap(),
            "2 observations",
        );
        let mut nan = frame(64);
        nan.eef_pos[1] = f32::NAN;
        refused(&encode(&[nan], "Stack").unwrap(), "robot0_eef_pos: NaN");
        let mut other = frame(64);
        let im = other.images.remove("agentview").unwrap();
        other.images.insert("frontview".into(), im);
        refused(
            &encode(&[other], "Stack").unwrap(),
            "agentview_image: missing",
        );
        // The policy endpoint without a policy.
        let e = decode(&encode(&[frame(64)], "Stack").unwrap(), Endpoint::Act, &s).unwrap_err();
        assert!(e.contains("no policy"), "{e}");
    }
}
