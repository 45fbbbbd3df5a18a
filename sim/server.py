#!/usr/bin/env python3
"""Seeker's thin robosuite server: one environment, driven over stdin/stdout.

Started by `seeker` (crates/seeker-sim) as a child process. It only wraps the environment;
every piece of task logic (experts, stages, boxes, success bookkeeping) lives in Rust.

Protocol: each message is a 4-byte little-endian length followed by that many bytes of
msgpack. Requests are maps with a "cmd" key; replies are maps with "ok": true and the
result, or "ok": false and "error" (one line). Images travel as raw bytes (uint8 HWC,
upright: robosuite's renders are flipped here), depth as raw little-endian uint16
millimetres.

Commands
  make      task, seed, cameras, image_size, depth, depth_size?, horizon?, control_delta? -> info
  reset     seed, render -> observation
  step      action [7], render -> observation + reward + goal [6]
  set_state state [..], render -> observation (re-rendering saved states)
  set_table_texture rgb (bytes) height width | rgb null -> the table's texture, kept over resets
  close     -> {} and exit
Observations carry the robot proprioception, object poses with world-frame points of their
geometry (for pixel boxes) and named sites, the flattened simulator state, success, and per
camera the image, optional depth (at depth_size), intrinsics and world_from_camera. A step's reply also carries
the OSC controller's goal after the action: world-frame position and axis-angle orientation,
the absolute action that Diffusion Policy's converter recovers by replaying states. With
control_delta false at make, step actions are such absolute goals (position, axis-angle,
gripper) instead of deltas.
"""
import os
import struct
import sys
import traceback

os.environ.setdefault("MUJOCO_GL", "egl")

# The protocol owns the process's original stdout; file descriptor 1 then points at stderr,
# so that anything C code prints there (MuJoCo's "WARNING: ..." lines go to fd 1 directly)
# can never land in the frame stream.
PROTOCOL_OUT = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)

import msgpack  # noqa: E402
import numpy as np  # noqa: E402

# Each task: robosuite env name, and how to find its objects of interest in the sim.
TASKS = {
    "Lift": "Lift",
    "Stack": "Stack",
    "PickPlaceCan": "PickPlaceCan",
    "NutAssemblySquare": "NutAssemblySquare",
}


def objects_of(task, env):
    """name -> (body id or None, extra sites {name: site id}, fixed box (lo, hi) or None)."""
    sim = env.sim
    body = sim.model.body_name2id
    if task == "Lift":
        return {"cube": (body(env.cube.root_body), {}, None)}
    if task == "Stack":
        return {
            "cubeA": (body(env.cubeA.root_body), {}, None),
            "cubeB": (body(env.cubeB.root_body), {}, None),
        }
    if task == "PickPlaceCan":
        obj = env.objects[env.object_id]
        center = env.target_bin_placements[env.object_to_id[obj.name.lower()]]
        half = np.array([env.bin_size[0] / 4, env.bin_size[1] / 4, 0.0])
        lo = center - half
        hi = center + half + np.array([0, 0, 0.1])
        return {
            "can": (env.obj_body_id[obj.name], {}, None),
            "bin": (None, {}, (lo, hi)),
        }
    if task == "NutAssemblySquare":
        nut = env.nuts[0]
        return {
            "nut": (env.obj_body_id[nut.name], {"handle": sim.model.site_name2id(nut.important_sites["handle"])}, None),
            "peg": (env.peg1_body_id, {}, None),
        }
    raise KeyError(task)


def geom_half_extents(model, g):
    """Half extents of geom g's box in its own frame, and the box centre offset."""
    t = model.geom_type[g]
    s = model.geom_size[g]
    # mjtGeom: 0 plane, 2 sphere, 3 capsule, 4 ellipsoid, 5 cylinder, 6 box, 7 mesh
    if t == 2:
        return np.array([s[0]] * 3), np.zeros(3)
    if t == 3:
        return np.array([s[0], s[0], s[0] + s[1]]), np.zeros(3)
    if t == 5:
        return np.array([s[0], s[0], s[1]]), np.zeros(3)
    if t in (4, 6):
        return np.array(s[:3]), np.zeros(3)
    if t == 7:
        mid = model.geom_dataid[g]
        a, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        v = model.mesh_vert[a : a + n]
        lo, hi = v.min(0), v.max(0)
        return (hi - lo) / 2, (hi + lo) / 2
    return None, None


def body_points(sim, body_id):
    """World-frame corners of the boxes of every geom in the body's subtree."""
    model, data = sim.model, sim.data
    subtree = {body_id}
    for b in range(model.nbody):
        p = b
        while p != 0 and p not in subtree:
            p = model.body_parentid[p]
        if p in subtree:
            subtree.add(b)
    pts = []
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    for g in range(model.ngeom):
        if model.geom_bodyid[g] not in subtree:
            continue
        half, centre = geom_half_extents(model, g)
        if half is None:
            continue
        local = centre + signs * half
        world = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
        pts.extend(world.tolist())
    return pts


def fault_injection(steps):
    """For the fault tests only: SEEKER_SIM_FAULT=crash|hang:<steps>:<flag file> makes the first
    server that reaches <steps> steps crash (or hang) once; the flag file marks it done."""
    spec = os.environ.get("SEEKER_SIM_FAULT")
    if not spec:
        return
    kind, at, flag = spec.split(":", 2)
    if steps == int(at) and not os.path.exists(flag):
        open(flag, "w").close()
        if kind == "crash":
            os._exit(3)
        import time
        time.sleep(3600)


class Server:
    def __init__(self):
        self.env = None
        self.steps = 0
        # The table's texture, [H, W, 3] uint8, re-applied after every model rebuild.
        self.table_texture = None

    def apply_table_texture(self):
        """Write the table texture into the model's texture memory and, when a render context
        exists, upload it (a context made later uploads the model's textures itself)."""
        if self.table_texture is None:
            return None
        model = self.env.sim.model._model
        gid = model.geom("table_visual").id
        mid = int(model.geom_matid[gid])
        if mid < 0:
            raise ValueError("the table has no material to texture")
        tid = int(np.ravel(model.mat_texid[mid])[0])
        if tid < 0:
            raise ValueError("the table's material has no texture")
        h, w = int(model.tex_height[tid]), int(model.tex_width[tid])
        src = self.table_texture
        rows = (np.arange(h) * src.shape[0] // h).clip(0, src.shape[0] - 1)
        cols = (np.arange(w) * src.shape[1] // w).clip(0, src.shape[1] - 1)
        fitted = src[rows][:, cols]
        adr = int(model.tex_adr[tid])
        model.tex_rgb[adr:adr + h * w * 3] = fitted.reshape(-1)
        ctx = getattr(self.env.sim, "_render_context_offscreen", None)
        if ctx is not None:
            # robosuite 1.4.1's own upload_texture passes its model wrapper, which mujoco
            # refuses; upload with the raw model on the context's GL context.
            import mujoco

            ctx.gl_ctx.make_current()
            mujoco.mjr_uploadTexture(model, ctx.con, tid)
        return {"texture_height": h, "texture_width": w}

    def make(self, req):
        import robosuite as suite
        from robosuite import load_controller_config

        task = req["task"]
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
        self.task = task
        self.cameras = list(req.get("cameras", ["agentview", "robot0_eye_in_hand"]))
        self.size = int(req.get("image_size", 240))
        self.depth = bool(req.get("depth", False))
        # Depth may have its own (square) size, DP3's 84 beside a larger colour image.
        self.depth_size = int(req.get("depth_size") or self.size)
        render = bool(req.get("render", True))
        controller = load_controller_config(default_controller="OSC_POSE")
        self.control_delta = bool(req.get("control_delta", True))
        controller["control_delta"] = self.control_delta
        kwargs = dict(
            robots="Panda",
            controller_configs=controller,
            has_renderer=False,
            has_offscreen_renderer=render,
            use_camera_obs=False,
            use_object_obs=True,
            ignore_done=True,
            control_freq=20,
            camera_names=self.cameras,
            camera_heights=self.size,
            camera_widths=self.size,
            camera_depths=self.depth,
            reward_shaping=False,
        )
        if req.get("seed") is not None:
            np.random.seed(int(req["seed"]) % 2**32)
        self.env = suite.make(TASKS[task], **kwargs)
        self.render_ok = render
        self.env.reset()
        self.objects = objects_of(task, self.env)
        return {
            "action_dim": int(self.env.action_dim),
            "objects": sorted(self.objects),
            "cameras": self.cameras,
            "image_size": self.size,
            "env_name": TASKS[task],
            "env_kwargs": {"robots": ["Panda"], "controller": "OSC_POSE", "control_freq": 20,
                           "control_delta": self.control_delta,
                           "camera_names": self.cameras, "camera_heights": self.size,
                           "camera_widths": self.size, "camera_depths": self.depth},
        }

    def observation(self, render):
        from robosuite.utils import camera_utils

        env, sim = self.env, self.env.sim
        robot = env.robots[0]
        eef_site = robot.eef_site_id
        grip = robot.gripper
        qpos_idx = robot._ref_gripper_joint_pos_indexes
        out = {
            "eef_pos": sim.data.site_xpos[eef_site].tolist(),
            "eef_quat": _xyzw(sim.data.get_body_xquat(robot.robot_model.eef_name)),
            "gripper_qpos": sim.data.qpos[qpos_idx].tolist(),
            "joint_pos": sim.data.qpos[robot._ref_joint_pos_indexes].tolist(),
            "joint_vel": sim.data.qvel[robot._ref_joint_vel_indexes].tolist(),
            "state": sim.get_state().flatten().tolist(),
            "success": bool(env._check_success()),
            "objects": {},
            "cameras": {},
        }
        for name, (bid, sites, fixed) in self.objects.items():
            if bid is not None:
                o = {
                    "pos": sim.data.body_xpos[bid].tolist(),
                    "quat": _xyzw(sim.data.body_xquat[bid]),
                    "points": body_points(sim, bid),
                }
            else:
                lo, hi = fixed
                pts = [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
                o = {"pos": ((lo + hi) / 2).tolist(), "quat": [0.0, 0.0, 0.0, 1.0], "points": pts}
            o["sites"] = {k: sim.data.site_xpos[s].tolist() for k, s in sites.items()}
            out["objects"][name] = o
        if render:
            if not self.render_ok:
                raise ValueError("rendering was not enabled at make")
            for cam in self.cameras:
                same = self.depth and self.depth_size == self.size
                rendered = sim.render(camera_name=cam, width=self.size, height=self.size, depth=same)
                img, depth = (rendered if same else (rendered, None))
                if self.depth and not same:
                    _, depth = sim.render(camera_name=cam, width=self.depth_size,
                                          height=self.depth_size, depth=True)
                c = {
                    "height": self.size,
                    "width": self.size,
                    "image": np.ascontiguousarray(img[::-1]).astype(np.uint8).tobytes(),
                    "intrinsics": camera_utils.get_camera_intrinsic_matrix(sim, cam, self.size, self.size).flatten().tolist(),
                    "world_from_camera": camera_utils.get_camera_extrinsic_matrix(sim, cam).flatten().tolist(),
                }
                if depth is not None:
                    metres = camera_utils.get_real_depth_map(sim, depth[::-1])
                    c["depth_mm"] = np.clip(np.round(metres * 1000), 0, 65535).astype("<u2").tobytes()
                    c["depth_height"] = c["depth_width"] = self.depth_size
                out["cameras"][cam] = c
        return out

    def controller_goal(self):
        """The OSC goal the last action set: world-frame position (3) + axis-angle (3)."""
        from robosuite.utils import transform_utils as T

        c = self.env.robots[0].controller
        rot = T.quat2axisangle(T.mat2quat(np.asarray(c.goal_ori)))
        return [float(v) for v in np.concatenate([np.asarray(c.goal_pos), rot])]

    def handle(self, req):
        cmd = req.get("cmd")
        if cmd == "make":
            return self.make(req)
        if cmd in ("ping", "close"):
            if os.environ.get("SEEKER_SIM_NOISE"):
                # For the tests: write to fd 1 the way C code does.
                os.write(1, b"WARNING: Nan, Inf or huge value in QACC\n")
            return {}
        if self.env is None:
            raise ValueError(f"'{cmd}' before 'make'")
        if cmd == "reset":
            if req.get("seed") is not None:
                np.random.seed(int(req["seed"]) % 2**32)
            self.env.reset()
            self.apply_table_texture()
            return self.observation(bool(req.get("render", False)))
        if cmd == "step":
            action = np.asarray(req["action"], dtype=np.float64)
            if action.shape != (self.env.action_dim,) or not np.all(np.isfinite(action)):
                raise ValueError(f"action must be {self.env.action_dim} finite numbers, got shape {action.shape}")
            self.steps += 1
            fault_injection(self.steps)
            _, reward, _, _ = self.env.step(action)
            out = self.observation(bool(req.get("render", False)))
            out["reward"] = float(reward)
            out["goal"] = self.controller_goal()
            return out
        if cmd == "set_state":
            state = np.asarray(req["state"], dtype=np.float64)
            self.env.sim.set_state_from_flattened(state)
            self.env.sim.forward()
            return self.observation(bool(req.get("render", False)))
        if cmd == "set_table_texture":
            if req.get("rgb") is None:
                self.table_texture = None
                return {}
            h, w = int(req["height"]), int(req["width"])
            rgb = np.frombuffer(req["rgb"], dtype=np.uint8)
            if h <= 0 or w <= 0 or rgb.size != h * w * 3:
                raise ValueError(f"table texture: {rgb.size} bytes for {h}x{w}x3")
            self.table_texture = rgb.reshape(h, w, 3).copy()
            return self.apply_table_texture()
        raise ValueError(f"unknown command {cmd!r}")


def _xyzw(wxyz):
    w, x, y, z = [float(v) for v in wxyz]
    return [x, y, z, w]


def read_msg(stream):
    head = stream.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack("<I", head)
    body = stream.read(n)
    if len(body) < n:
        return None
    return msgpack.unpackb(body, raw=False)


def write_msg(stream, obj):
    body = msgpack.packb(obj, use_bin_type=True)
    stream.write(struct.pack("<I", len(body)) + body)
    stream.flush()


def main():
    inp, out = sys.stdin.buffer, PROTOCOL_OUT
    # Python-level prints follow fd 1 to stderr as well.
    sys.stdout = sys.stderr
    server = Server()
    while True:
        try:
            req = read_msg(inp)
        except Exception as e:  # a malformed frame: say so and stop
            write_msg(out, {"ok": False, "error": f"bad message: {e}"})
            return
        if req is None:
            return
        try:
            reply = server.handle(req)
            reply["ok"] = True
        except Exception as e:
            traceback.print_exc(file=sys.stderr)
            reply = {"ok": False, "error": f"{type(e).__name__}: {e}".splitlines()[0]}
        write_msg(out, reply)
        if req.get("cmd") == "close":
            return


if __name__ == "__main__":
    main()
