//! The stages of a pick-and-place episode and the stage-aware oracle ROI built from them:
//! the rule collection writes as `obs/oracle_bbox_<cam>` and `seeker eval-roi` scores against.
//!
//! Stored per demo (by `seeker sim collect`): `obs/stage [T]` (0 reach, 1 grasp, 2 carry,
//! 3 place, 4 release), `obs/stage_object [T]` and `obs/stage_target [T]`, indices into the
//! demo attribute `objects` (comma-separated names; -1 for none; the target is -1 while
//! reaching and grasping), and `obs/<cam>_bbox_<object> [T,4]` per object.

use crate::error::{DataError, Result};
use crate::image::BoxPx;
use crate::robomimic::Dataset;

/// Where an episode is, from the expert's phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[repr(i64)]
pub enum Stage {
    /// Moving to the object to pick.
    Reach = 0,
    /// Closing on it.
    Grasp = 1,
    /// Holding it, moving it to the target (or lifting it).
    Carry = 2,
    /// Lowering it onto the target.
    Place = 3,
    /// Letting go and backing off.
    Release = 4,
}

impl Stage {
    pub const ALL: [Stage; 5] = [
        Stage::Reach,
        Stage::Grasp,
        Stage::Carry,
        Stage::Place,
        Stage::Release,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Reach => "reach",
            Stage::Grasp => "grasp",
            Stage::Carry => "carry",
            Stage::Place => "place",
            Stage::Release => "release",
        }
    }

    /// The stage stored as `code` in `obs/stage`.
    pub fn from_code(code: i64) -> Option<Stage> {
        usize::try_from(code)
            .ok()
            .and_then(|i| Stage::ALL.get(i).copied())
    }

    /// Whether the oracle ROI is the picked object alone (reaching, grasping) rather than
    /// the union of the held object and its target (carrying, placing, releasing).
    pub fn looks_at_object_only(self) -> bool {
        matches!(self, Stage::Reach | Stage::Grasp)
    }
}

/// The stage-aware oracle ROI of one frame. `held`: the picked object's box (`None` when the
/// task names no picked object: the whole frame); `target`: its target's box, if the task has
/// one. While reaching and grasping it is the picked object's box; while carrying, placing
/// and releasing, the union of the held object and its target, or the held object alone when
/// there is no target or the target is out of view (an empty box, which sits at a border and
/// would add nothing but a stretch to it).
pub fn oracle_box(
    stage: Stage,
    held: Option<BoxPx>,
    target: Option<BoxPx>,
    frame_w: usize,
    frame_h: usize,
) -> BoxPx {
    let Some(held) = held else {
        return BoxPx::full(frame_w, frame_h);
    };
    match target {
        Some(t) if !stage.looks_at_object_only() && t.area() > 0.0 => held.union(&t),
        _ => held,
    }
}

/// The object a stage acts on (what the hit rate asks the ROI to hold): the picked object
/// while reaching and grasping, its target afterwards (the picked object when there is none).
pub fn acted_on(stage: Stage, picked: Option<usize>, target: Option<usize>) -> Option<usize> {
    if stage.looks_at_object_only() {
        picked
    } else {
        target.or(picked)
    }
}

/// The stage annotation of one demo, as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoStages {
    /// The demo attribute `objects`.
    pub objects: Vec<String>,
    pub stages: Vec<Stage>,
    /// Index into `objects` of the picked object, per frame.
    pub picked: Vec<Option<usize>>,
    /// Index into `objects` of the target, per frame (`None` while reaching and grasping).
    pub target: Vec<Option<usize>>,
}

impl DemoStages {
    /// Reads `obs/stage`, `obs/stage_object`, `obs/stage_target` and the `objects` attribute.
    pub fn read(ds: &Dataset, demo: usize) -> Result<DemoStages> {
        let (name, t) = ds
            .demos()
            .get(demo)
            .map(|d| (d.name.clone(), d.len))
            .ok_or_else(|| {
                DataError::Invalid(format!(
                    "{}: demo index {demo} is out of range",
                    ds.path().display()
                ))
            })?;
        let objects: Vec<String> = ds
            .demo_string_attr(demo, "objects")
            .ok_or_else(|| {
                DataError::layout(
                    ds.path(),
                    format!("data/{name}.attrs[objects]"),
                    "missing: expected the comma-separated object names the stage indices refer to",
                )
            })?
            .split(',')
            .map(str::to_string)
            .collect();
        let column = |key: &str| -> Result<Vec<i64>> {
            let a = ds.array(demo, key)?;
            if a.shape() != [t] {
                return Err(DataError::layout(
                    ds.path(),
                    format!("data/{name}/{key}"),
                    format!("expected [{t}] (one per frame), found {:?}", a.shape()),
                ));
            }
            Ok(a.read_all_f32()?.into_iter().map(|x| x as i64).collect())
        };
        let index = |key: &str, v: i64| -> Result<Option<usize>> {
            if v < 0 {
                return Ok(None);
            }
            match usize::try_from(v).ok().filter(|&i| i < objects.len()) {
                Some(i) => Ok(Some(i)),
                None => Err(DataError::value(
                    ds.path(),
                    format!("data/{name}/{key}"),
                    format!("index {v} but `objects` has {} names", objects.len()),
                )),
            }
        };
        let stages = column("obs/stage")?
            .into_iter()
            .enumerate()
            .map(|(f, c)| {
                Stage::from_code(c).ok_or_else(|| {
                    DataError::value(
                        ds.path(),
                        format!("data/{name}/obs/stage"),
                        format!("frame {f}: stage {c}, expected 0..=4"),
                    )
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let picked = column("obs/stage_object")?
            .into_iter()
            .map(|v| index("obs/stage_object", v))
            .collect::<Result<Vec<_>>>()?;
        let target = column("obs/stage_target")?
            .into_iter()
            .map(|v| index("obs/stage_target", v))
            .collect::<Result<Vec<_>>>()?;
        Ok(DemoStages {
            objects,
            stages,
            picked,
            target,
        })
    }
}

/// Reads `obs/<cam>_bbox_<object> [T,4]` of every object of `stages`, per object and frame.
pub fn read_object_boxes(
    ds: &Dataset,
    demo: usize,
    camera: &str,
    stages: &DemoStages,
) -> Result<Vec<Vec<BoxPx>>> {
    stages
        .objects
        .iter()
        .map(|o| read_boxes(ds, demo, &format!("obs/{camera}_bbox_{o}")))
        .collect()
}

/// Reads a `[T,4]` box key (x_min, y_min, x_max, y_max).
pub fn read_boxes(ds: &Dataset, demo: usize, key: &str) -> Result<Vec<BoxPx>> {
    let (name, t) = ds
        .demos()
        .get(demo)
        .map(|d| (d.name.clone(), d.len))
        .unwrap_or_default();
    let a = ds.array(demo, key)?;
    if a.shape() != [t, 4] {
        return Err(DataError::layout(
            ds.path(),
            format!("data/{name}/{key}"),
            format!(
                "expected [{t}, 4] (x_min, y_min, x_max, y_max per frame), found {:?}",
                a.shape()
            ),
        ));
    }
    Ok(a.read_all_f32()?
        .chunks_exact(4)
        .map(|b| BoxPx::new(b[0], b[1], b[2], b[3]))
        .collect())
}

/// The oracle box of every frame of a demo from its stages and per-object boxes
/// ([`oracle_box`] frame by frame).
pub fn oracle_boxes(
    stages: &DemoStages,
    object_boxes: &[Vec<BoxPx>],
    frame_w: usize,
    frame_h: usize,
) -> Vec<BoxPx> {
    let at = |o: Option<usize>, t: usize| o.and_then(|o| object_boxes.get(o)?.get(t).copied());
    (0..stages.stages.len())
        .map(|t| {
            oracle_box(
                stages.stages[t],
                at(stages.picked[t], t),
                at(stages.target[t], t),
                frame_w,
                frame_h,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DatasetWriter, WriteOptions};

    #[test]
    fn the_rule_follows_the_stage() {
        let a = BoxPx::new(10.0, 10.0, 20.0, 20.0);
        let b = BoxPx::new(50.0, 60.0, 70.0, 80.0);
        let u = BoxPx::new(10.0, 10.0, 70.0, 80.0);
        assert_eq!(oracle_box(Stage::Reach, Some(a), Some(b), 100, 100), a);
        assert_eq!(oracle_box(Stage::Grasp, Some(a), Some(b), 100, 100), a);
        for s in [Stage::Carry, Stage::Place, Stage::Release] {
            assert_eq!(oracle_box(s, Some(a), Some(b), 100, 100), u);
            assert_eq!(oracle_box(s, Some(a), None, 100, 100), a, "Lift");
            let gone = BoxPx::new(100.0, 30.0, 100.0, 40.0);
            assert_eq!(
                oracle_box(s, Some(a), Some(gone), 100, 100),
                a,
                "target out of view"
            );
        }
        assert_eq!(
            oracle_box(Stage::Carry, None, Some(b), 100, 90),
            BoxPx::full(100, 90)
        );
        assert_eq!(acted_on(Stage::Grasp, Some(0), Some(1)), Some(0));
        assert_eq!(acted_on(Stage::Place, Some(0), Some(1)), Some(1));
        assert_eq!(acted_on(Stage::Carry, Some(0), None), Some(0));
        assert_eq!(Stage::from_code(4), Some(Stage::Release));
        assert_eq!(Stage::from_code(5), None);
        assert_eq!(Stage::from_code(-1), None);
    }

    /// A demo laid out as collection writes it, with its oracle written out by hand: the rule
    /// read back from the file gives the same boxes.
    #[test]
    fn the_rule_reproduces_the_stored_oracle() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("demo.hdf5");
        let mut w = DatasetWriter::create(
            &path,
            &serde_json::json!({"env_name": "Stack"}),
            WriteOptions::default(),
        )
        .unwrap();
        let mut d = w.demo().unwrap();
        let t = 6;
        d.write("actions", &[t, 7], &vec![0.0f64; t * 7]).unwrap();
        let stage: Vec<i64> = vec![0, 1, 2, 2, 3, 4];
        let picked = vec![0i64; t];
        let target: Vec<i64> = vec![-1, -1, 1, 1, 1, 1];
        let a: Vec<f32> = (0..t)
            .flat_map(|i| [10.0 + i as f32, 10.0, 30.0 + i as f32, 25.0])
            .collect();
        // cubeB, out of view at frame 3 (empty box at the right border).
        let b: Vec<f32> = (0..t)
            .flat_map(|i| match i {
                3 => [64.0, 40.0, 64.0, 50.0],
                _ => [40.0, 35.0, 55.0, 50.0],
            })
            .collect();
        let oracle: Vec<f32> = vec![
            10.0, 10.0, 30.0, 25.0, // reach: cubeA
            11.0, 10.0, 31.0, 25.0, // grasp: cubeA
            12.0, 10.0, 55.0, 50.0, // carry: cubeA ∪ cubeB
            13.0, 10.0, 33.0, 25.0, // carry, cubeB out of view: cubeA
            14.0, 10.0, 55.0, 50.0, // place
            15.0, 10.0, 55.0, 50.0, // release
        ];
        d.write("obs/stage", &[t], &stage).unwrap();
        d.write("obs/stage_object", &[t], &picked).unwrap();
        d.write("obs/stage_target", &[t], &target).unwrap();
        d.write("obs/agentview_bbox_cubeA", &[t, 4], &a).unwrap();
        d.write("obs/agentview_bbox_cubeB", &[t, 4], &b).unwrap();
        d.write("obs/oracle_bbox_agentview", &[t, 4], &oracle)
            .unwrap();
        d.string_attr("objects", "cubeA,cubeB").unwrap();
        d.finish().unwrap();
        w.finish().unwrap();

        let ds = Dataset::open(&path).unwrap();
        let st = DemoStages::read(&ds, 0).unwrap();
        assert_eq!(st.stages[2], Stage::Carry);
        assert_eq!(st.target[0], None);
        assert_eq!(st.target[2], Some(1));
        let boxes = read_object_boxes(&ds, 0, "agentview", &st).unwrap();
        let got = oracle_boxes(&st, &boxes, 64, 64);
        let stored = read_boxes(&ds, 0, "obs/oracle_bbox_agentview").unwrap();
        assert_eq!(got, stored);
        let err = read_boxes(&ds, 0, "obs/stage").unwrap_err().to_string();
        assert!(
            err.contains("demo.hdf5") && err.contains("expected [6, 4]") && err.contains("[6]"),
            "{err}"
        );
    }
}
