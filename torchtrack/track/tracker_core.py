"""The personalised real-time tracker (paper Sect. IV; Baak et al. 2011 with a personalised body).

Per frame and stream (:meth:`BatchTracker.step`; streams are batched stage by stage):

1. **Segment** the person (:func:`.fusion.segment_frame`): the first frame and every
   frame without a track use :func:`torchtrack.sensor.segment.segment_foreground`,
   which also finds the floor and background planes; while tracking, a fast gate
   reuses those planes (range, plane removal, a cylinder around the last pelvis, the
   last bounding box grown by ``roi_margin``, speck removal). Depth is decimated to
   ``process_width`` first (320: a 640x480 frame is processed at 320x240).
2. **Cloud** in the world frame (camera extrinsics) -> the model space (identity here,
   scaled for the baseline), at most ``max_cloud_points`` of it in a k-d tree.
3. **Local optimisation** (:mod:`.local_opt`) from a constant-velocity prediction of the
   last pose (the prediction is only the initial guess): ``local_iterations`` damped
   Gauss-Newton iterations of the d_tau energy, shape fixed, all streams in one batch.
4. **Features and lookup** (:mod:`.hypotheses`): five geodesic extrema (:mod:`.geodesic`), labelled from their
   geodesic structure (and, while tracking, also by the last pose's end effectors),
   ambiguous sides queried with swapped labels; k database poses per stream, one faiss
   query for all streams sharing a database; with ``depth_rerank`` (and a database with
   depth descriptors) ``rerank_candidates`` poses per variant are re-ranked by the
   cloud's low-resolution depth descriptor (:meth:`.database.PoseDatabase.query_cloud`). A tracked stream queries at least every
   ``lookup_every`` frames and whenever its local result scores worse than
   ``lookup_ratio`` times its running level (a cut, a jump, a slip): a frame the local
   optimisation explains well cannot be improved by a database pose.
5. **Late fusion** (:mod:`.fusion`): database poses re-placed at the cloud centroid,
   every hypothesis (database poses, the local result) scored with the symmetric sparse
   distance, the best kept (the local result wins within ``switch_margin``); the best
   database pose is refined too when the local result wins (``refine_challenger``). With
   ``reflect_lookup`` the database poses also compete as their depth-reflected twins
   (:mod:`.continuity`), and ``flip_margin`` makes a hypothesis that turns the tracked
   facing round win by more.
   Refinement: ``refine_iterations`` more for the local result, ``database_iterations``
   for database poses, ``init_iterations`` when (re-)initialising; the refined scores
   pick the result.
6. **Output**: pose, 51 joints (world), optional mesh; confidence from the final score;
   optional one-euro smoothing of the output (the tracking state stays unfiltered).

Lost track: no person in the frame gives ``lost=True``, confidence 0 and the last
pose held, and drops the track: when somebody is seen again the tracker
re-initialises from the database (also queried as if seen from ``init_lookup_yaws``
further round: recorded motion mostly faces the camera) plus standing poses (facing the camera and turned
by ``init_yaws``) and, with ``reflect_init``, their depth-reflected twins (:mod:`.continuity`;
the best of the other facing is refined too) with ``init_iterations``. The best refined start
of the other facing is then tracked alongside for ``rival_frames`` frames (local optimisation
only) and replaces the track if its mean local score is lower: one frame hardly tells front
from back, several do. A final score
above ``lost_score`` for ``lost_after`` frames in a row also reports ``lost=True``
(confidence 0), while the local track continues and the database is queried on every
frame until the score recovers (discarding a partly right track for a worse re-initialisation was measured
to be worse on poses the database does not cover).

Ablations (``TrackerConfig.mode``): "full"; "local" (local optimisation alone, started
from a standing pose); "database" (database lookup and scoring alone, no optimisation).

Shapes: B streams, H x W depth, J = 51 joints, P vertices, k hypotheses.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import replace

import torch

from ..body import Actor
from ..body import poses as named_poses
from ..body import skeleton as sk
from ..errors import TorchtrackError
from ..runtime import torch_threads
from ..sensor.camera import PinholeCamera
from ..sensor.camera_pose import CameraPose, camera_pose_of, refresh_camera_pose
from . import continuity as ct
from . import fusion as fu
from . import hypotheses as hy
from . import local_opt as lo
from .smoothing import OneEuroFilter, constant_velocity, unwrap_yaw
from .tracker_records import (MODES, Candidate, LocalResult, Selection, StageClock, StageTimings, StreamState,
                              TrackerConfig, TrackResult)

log = logging.getLogger(__name__)

__all__ = ["MODES", "BatchTracker", "StageTimings", "StreamState", "TrackResult", "Tracker", "TrackerConfig"]


class BatchTracker:
    """Track B depth streams at once on one device.

    ``BatchTracker(model, actors, databases, cameras, config)``: one actor, database (a
    :class:`~.database.PoseDatabase` built for that actor; None only in "local" mode) and
    camera per stream (a single object is used for every stream). ``step(depths)`` takes
    B depth images (B, H, W) or a list of (H, W) tensors, metres, and returns B
    :class:`TrackResult`. Streams are independent: a batch gives the same results as B
    single trackers with the same config.
    """

    def __init__(self, model, actors, databases, cameras, config: TrackerConfig = TrackerConfig(),
                 num_streams: int | None = None):
        self.model, self.config = model, config
        n = num_streams or max(len(x) if isinstance(x, (list, tuple)) else 1 for x in (actors, databases, cameras))
        as_list = lambda x: list(x) if isinstance(x, (list, tuple)) else [x] * n
        actors, databases, cameras = as_list(actors), as_list(databases), as_list(cameras)
        if not len(actors) == len(databases) == len(cameras) == n:
            raise TorchtrackError(f"{len(actors)} actors, {len(databases)} databases, {len(cameras)} cameras "
                                  f"for {n} streams")
        self.ids = lo.tracking_vertex_ids(model, max(config.num_tracking_vertices, config.fusion.num_vertices))
        self.vertex_spacing = lo.point_spacing(model.template[self.ids[:config.fusion.num_vertices]])
        self.streams = [self._new_stream(a, d, c) for a, d, c in zip(actors, databases, cameras)]

    # ---------------------------------------------------------------- state
    def _model_actor(self, actor: Actor) -> Actor:
        return actor

    def _new_stream(self, actor: Actor, database, camera: PinholeCamera) -> StreamState:
        body = self._model_actor(actor)
        if camera is None:
            raise TorchtrackError("the tracker needs a camera (intrinsics; extrinsics are estimated from the "
                                  "depth when missing)")
        if self.config.mode != "local":
            _check_database(database, body)
        rest = body.rest_vertices.to(self.model.template)
        gen = torch.Generator().manual_seed(int(self.config.seed))
        dt = self.model.template.dtype
        pose = camera_pose_of(camera) if camera.has_extrinsics else None
        return StreamState(body, database, camera, lo.body_template(self.model, rest, self.ids), rest,
                       lo.SpaceMap.identity(dt), gen, filter=OneEuroFilter(self.config.smoothing),
                       intrinsics=camera, camera_pose=pose)

    def reset(self, stream: int | None = None, actor: Actor | None = None, camera: PinholeCamera | None = None,
              database=None) -> None:
        """Forget the tracking state of every stream (or of ``stream``); optionally switch its actor,
        camera or database."""
        targets = range(len(self.streams)) if stream is None else [stream]
        for b in targets:
            s = self.streams[b]
            new_db = database if database is not None else s.database
            if actor is not None and database is None and self.config.mode != "local":
                _check_database(new_db, self._model_actor(actor))
            self.streams[b] = self._new_stream(actor if actor is not None else s.actor, new_db,
                                               camera if camera is not None else s.intrinsics)

    @property
    def num_streams(self) -> int:
        return len(self.streams)

    @property
    def camera_poses(self) -> list[CameraPose | None]:
        """Each stream's camera pose in use (None until estimated from its first frame)."""
        return [s.camera_pose for s in self.streams]

    @property
    def actors(self) -> list[Actor]:
        """The body each stream poses (the mean body for the baseline)."""
        return [s.actor for s in self.streams]

    # ---------------------------------------------------------------- step
    def step(self, depths) -> list[TrackResult]:
        """Track one frame per stream: depths (B, H, W) or B tensors (H, W), metres (0 = no return)."""
        depths = list(depths)
        if len(depths) != self.num_streams:
            raise TorchtrackError(f"{len(depths)} depth frames for {self.num_streams} streams")
        with torch_threads(self.config.threads), torch.inference_mode():
            results = self._step(depths)
        return [_plain_tensors(r) for r in results]  # type: ignore[misc]

    def _step(self, depths: list, only: Sequence[int] | None = None) -> list[TrackResult | None]:
        """One frame for every stream, or only for streams ``only`` (the others keep their state
        and get None)."""
        cfg, B = self.config, self.num_streams
        run = list(range(B)) if only is None else sorted(only)
        clock = StageClock()
        obs: list[lo.Observation | None] = [None] * B
        crops: list = [None] * B
        for b in run:
            obs[b], crops[b] = self._segment(self.streams[b], torch.as_tensor(depths[b]))
        clock.lap("segment")
        active = [b for b in run if obs[b] is not None]
        local = self._local(active, obs)
        clock.lap("local")
        hyps = self._lookup(self._need_lookup(active, obs, local), obs, crops, clock) if cfg.mode != "local" else {}
        cands = self._fuse(active, obs, hyps, local)
        clock.lap("fusion")
        final = self._refine(obs, cands, local)
        clock.lap("refine")
        return self._outputs(run, obs, final, clock)

    def _update_camera(self, s: StreamState, depth: torch.Tensor) -> None:
        """The camera pose from the depth when none is known, checked every ``camera_check_every``
        frames for a bumped camera (:func:`torchtrack.sensor.camera_pose.refresh_camera_pose`)."""
        c = self.config
        new = refresh_camera_pose(s.camera_pose, depth, s.intrinsics, s.frame,
                                  stature=float(s.rest_vertices[:, 2].max() - s.rest_vertices[:, 2].min()),
                                  every=c.camera_check_every, check_width=c.camera_check_width,
                                  change_deg=c.camera_change_deg, change_m=c.camera_change_m)
        if new is not None:
            if s.camera_pose is not None:
                log.info("camera pose changed (%s): %s", new.note, new.to_dict())
            self._set_camera(s, new)

    def _set_camera(self, s: StreamState, pose: CameraPose) -> None:
        s.set_camera_pose(pose)
        self._camera_changed(s)

    def _camera_changed(self, s: StreamState) -> None:
        """Hook for subclasses whose per-stream state depends on the world frame."""

    def _segment(self, s: StreamState, depth: torch.Tensor):
        if tuple(depth.shape) != s.intrinsics.shape:
            raise TorchtrackError(f"depth frame is {tuple(depth.shape)} (H, W), the camera {s.intrinsics.shape}")
        self._update_camera(s, depth)
        d, cam = fu.decimate(depth, s.camera, self.config.process_width)
        tracking = s.pose is not None
        c = self.config
        seg = c.segment
        if not s.camera_pose.floor_known and seg.floor == "auto":
            seg = replace(seg, floor="ransac")
        mask, planes, _ = fu.segment_frame(d, cam, s.gate if tracking else None, s.centre if tracking else None,
                                           s.bbox, c.gate, seg)
        if s.gate is None or s.gate.planes != planes:
            s.gate = fu.SceneGate(cam, planes)
        if mask is None:
            s.observation, s.bbox = None, None
            return None, None
        s.bbox = fu.mask_bbox(mask)
        ob, pts = fu.build_observation(d, cam, mask, s.space, s.generator, c.max_cloud_points, seg)
        s.observation = ob
        return ob, (mask, pts)

    def _need_lookup(self, active, obs, local) -> list[int]:
        """Streams that query the database this frame.

        Every stream without a local result does. A tracked stream does at least every
        ``lookup_every`` frames, and in between only when its local result scores worse
        than ``lookup_ratio`` times its running score level (a jump, a cut, a slip into a
        wrong pose); a well-tracked frame cannot be improved by a database pose anyway."""
        cfg = self.config
        if local is None or cfg.lookup_every <= 1 or cfg.lookup_ratio is None:
            return active
        score = dict(zip(local.streams, local.scores.tolist()))
        out = []
        for b in active:
            s = self.streams[b]
            due = (s.since_lookup + 1 >= cfg.lookup_every or b not in score or s.score_level is None
                   or s.bad > 0)
            if due or score[b] > cfg.lookup_ratio * s.score_level:
                out.append(b)
        for b in active:
            self.streams[b].since_lookup = 0 if b in out else self.streams[b].since_lookup + 1
        return out

    def _lookup(self, active, obs, crops, clock: StageClock) -> dict:
        """Placed database poses per stream: {b: (k', 31)} (:func:`.hypotheses.database_hypotheses`)."""
        return hy.database_hypotheses(self.streams, active, obs, crops, self.config, self.model.template, clock)

    def _local(self, active, obs) -> LocalResult | None:
        """Local optimisation of the tracked streams from a constant-velocity prediction (None:
        no stream is tracked); its GN state keeps the Jacobians, ready to continue. Streams with a
        rival (``rival_frames``) optimise it in the same batch, and it may replace the track."""
        cfg = self.config
        tracked = [b for b in active if self.streams[b].pose is not None and cfg.mode != "database"]
        if not tracked:
            return None
        rivals = [b for b in tracked if self.streams[b].rival is not None]
        rows = tracked + rivals
        starts = ([(self.streams[b].pose, self.streams[b].before) for b in tracked]
                  + [(self.streams[b].rival, self.streams[b].rival_before) for b in rivals])
        pred = torch.stack([constant_velocity(q[None], None if before is None else before[None], cfg.prediction_gain)[0]
                            for q, before in starts])
        tpl = lo.stack_templates([s.template for s in self.streams], rows)
        st = lo.gn_start(self.model, tpl, pred, cfg.local)
        st = lo.gn_iterate(self.model, tpl, st, [obs[b] for b in rows], cfg.local, cfg.local_iterations,
                           keep_jacobian=True)
        sc = fu.score_hypotheses(st.posed, torch.tensor(rows), obs, cfg.fusion, self.vertex_spacing).score
        keep = list(range(len(tracked)))
        for j, b in enumerate(rivals):
            mine, theirs = tracked.index(b), len(tracked) + j
            if self._rival_step(b, st.poses[theirs], float(sc[mine]), float(sc[theirs])):
                keep[mine] = theirs
        if not rivals:
            return LocalResult(tracked, st, sc)
        at = torch.tensor(keep)
        return LocalResult(tracked, st.rows(at), sc[at])

    def _rival_step(self, b: int, pose: torch.Tensor, score: float, rival_score: float) -> bool:
        """Stream b's rival moved to ``pose`` (31,) this frame; after ``rival_frames`` frames decide.
        True: the rival won, the track continues from it (its previous pose becomes the track's,
        so the next prediction carries the rival's velocity)."""
        s, cfg = self.streams[b], self.config
        s.rival_lead += score - rival_score
        s.rival_age += 1
        s.rival_before, s.rival = s.rival, pose.clone()
        if s.rival_age < cfg.rival_frames:
            return False
        won = s.rival_lead / s.rival_age > cfg.rival_margin
        if won:
            s.pose, s.before = s.rival_before, None
            s.filter.reset()
            log.debug("stream %d: the other-facing rival won after %d frames", b, s.rival_age)
        s.drop_rival()
        return won

    def _fuse(self, active, obs, hyps, local: LocalResult | None) -> list[Candidate]:
        """Hypotheses to refine, one :class:`Candidate` each.

        Database poses (and, without a track, a standing pose) are re-placed at the cloud
        and scored; with the local result they compete for the best score per stream (the
        local result wins within ``switch_margin``). With ``fusion.refine_challenger`` the
        best of each kind is refined on a tracked frame: the local result (also when a database
        pose wins the unrefined scoring, ``fusion.keep_local``), the best whole-body database
        pose and the best per-limb hypothesis, and the refined scores decide (a local minimum
        is left as soon as a database pose explains the frame better after the same
        refinement)."""
        cfg = self.config
        poses, stream, twins = [], [], {}
        for b in active:
            cand = [hyps[b]] if b in hyps and hyps[b].shape[0] else []
            if self.streams[b].pose is None and cfg.mode != "database":
                cand.append(hy.standing_poses(self.streams[b], obs[b], cfg.init_yaws, self.model.template.dtype))
            fresh_start = self.streams[b].pose is None
            if cand and ((fresh_start and cfg.reflect_init) or (not fresh_start and cfg.reflect_lookup)):
                # front/back: see .continuity
                cand.append(ct.reflected_twins(torch.cat(cand), ct.stream_heading(obs[b]), cfg.reflect_min_turn))
            if cand and cfg.reflect_local and local is not None and b in local.streams:
                tw = ct.reflected_twins(local.state.poses[local.streams.index(b)][None], ct.stream_heading(obs[b]),
                                        cfg.reflect_min_turn)
                if tw.shape[0]:
                    twins[b] = len(stream) + sum(x.shape[0] for x in cand)
                    cand.append(tw)
            if cand:
                c = torch.cat(cand)
                poses.append(c)
                stream += [b] * c.shape[0]
        q = torch.cat(poses) if poses else torch.zeros(0, sk.NUM_DOF, dtype=self.model.template.dtype)
        st = torch.tensor(stream, dtype=torch.long)
        sc = torch.zeros(0, dtype=q.dtype)
        if q.shape[0]:
            tpl = lo.stack_templates([s.template for s in self.streams], st)
            posed = lo.pose_body(self.model, tpl, q, vertex_slice=cfg.fusion.num_vertices)
            q, shift = fu.replace_at_cloud(q, posed, st, obs, cfg.fusion.num_vertices)
            sc = fu.score_hypotheses(posed.shifted(shift), st, obs, cfg.fusion, self.vertex_spacing).score
        n_db = n_plain = q.shape[0]  # database rows; then the local rows, then the per-limb hypotheses
        rows = torch.full((n_db,), -1, dtype=torch.long)
        if local is not None:
            tracked, ls = local.streams, local.state
            lst = torch.tensor(tracked, dtype=torch.long)
            q, sc, st = torch.cat([q, ls.poses]), torch.cat([sc, local.scores]), torch.cat([st, lst])
            rows = torch.cat([rows, torch.arange(len(tracked))])
            n_plain = q.shape[0]
            cq, cst = fu.limb_hypotheses(q[:n_db], sc[:n_db], st[:n_db], tracked, ls.poses,
                                         cfg.fusion.limb_candidates)
            if cq.shape[0]:
                tpl = lo.stack_templates([s.template for s in self.streams], cst)
                posed = lo.pose_body(self.model, tpl, cq, vertex_slice=cfg.fusion.num_vertices)
                csc = fu.score_hypotheses(posed, cst, obs, cfg.fusion, self.vertex_spacing).score
                q, sc, st = torch.cat([q, cq]), torch.cat([sc, csc]), torch.cat([st, cst])
                rows = torch.cat([rows, torch.full((cq.shape[0],), -1, dtype=torch.long)])
        is_local = rows >= 0
        composite = torch.arange(q.shape[0]) >= n_plain
        pen = self._flip_penalty(q, st)
        pick = fu.select_best(sc + pen, st, is_local, self.num_streams, cfg.fusion.switch_margin)
        fresh = ~is_local
        out = []
        for b in active:
            s = self.streams[b]
            picks = [int(pick[b])]
            if picks[0] >= 0 and s.pose is None and cfg.reflect_init:  # the best of the other facing too
                away = fresh & ct.facing_differs(q[:, 3], q[picks[0], 3])
                picks += fu.best_of_stream(sc, st, b, 1, allowed=away)
            elif picks[0] >= 0 and s.pose is not None and cfg.fusion.refine_challenger:
                # the best of each kind is refined and the refined scores decide: the local result,
                # the best whole-body database pose (ranked with the facing prior: a flipped twin
                # must not take a challenger's place) and the best per-limb hypothesis
                if cfg.fusion.keep_local:  # adds nothing when the local result won: it is picks[0]
                    picks += fu.best_of_stream(sc, st, b, 1, allowed=is_local)
                picks += fu.best_of_stream(sc + pen, st, b, 1, allowed=fresh & ~composite)
                picks += fu.best_of_stream(sc + pen, st, b, 1, allowed=composite)
            if b in twins:
                picks.append(twins[b])
            for i in dict.fromkeys(picks):  # distinct, in order
                if i < 0:
                    continue
                kind = "local" if is_local[i] else ("init" if s.pose is None else "database")
                pose = q[i] if s.pose is None else unwrap_yaw(q[i][None], s.pose[None])[0]
                out.append(Candidate(b, kind, pose, int(rows[i])))
        return out

    def _flip_penalty(self, q: torch.Tensor, st: torch.Tensor) -> torch.Tensor:
        """(H,) :func:`.continuity.flip_penalty` of hypotheses q (H, 31) of streams st (H,)."""
        if self.config.flip_margin <= 0 or q.shape[0] == 0:
            return torch.zeros(q.shape[0], dtype=q.dtype)
        ref = torch.tensor([float("nan") if self.streams[b].pose is None else float(self.streams[b].pose[3])
                            for b in st.tolist()], dtype=q.dtype)
        return ct.flip_penalty(q[:, 3], ref, self.config.flip_margin)

    def _refine(self, obs, cands: list[Candidate], local: LocalResult | None) -> Selection:
        """Refine the candidates and keep the best per stream."""
        cfg = self.config
        if not cands:
            return Selection([], None, None, None, {})
        st = [c.stream for c in cands]
        tpl = lo.stack_templates([s.template for s in self.streams], st)
        o = [obs[b] for b in st]
        if cfg.mode == "database":
            q = torch.stack([c.pose for c in cands])
            posed = lo.pose_body(self.model, tpl, q)
        else:
            cont = [i for i, c in enumerate(cands) if c.kind == "local"]
            fresh = [i for i, c in enumerate(cands) if c.kind != "local"]
            parts = []
            if cont:
                parts.append(local.state.rows(torch.tensor([cands[i].local_row for i in cont])))
            if fresh:
                tf = lo.stack_templates([self.streams[st[i]].template for i in fresh])
                parts.append(lo.gn_start(self.model, tf, torch.stack([cands[i].pose for i in fresh]), cfg.local))
            state = lo.cat_states(parts) if len(parts) > 1 else parts[0]
            state = state.rows(torch.argsort(torch.tensor(cont + fresh)))  # back to the order of cands
            budget = {"init": cfg.init_iterations, "database": cfg.database_iterations, "local": cfg.refine_iterations}
            state = self._iterate_rows(state, [budget[c.kind] for c in cands], st, o)
            q, posed = state.poses, state.posed
        sc = fu.score_hypotheses(posed, torch.arange(len(cands)), o, cfg.fusion, self.vertex_spacing).score
        is_local = torch.tensor([c.kind == "local" for c in cands])
        pen = self._flip_penalty(q, torch.tensor(st))
        pick = fu.select_best(sc + pen, torch.tensor(st), is_local, self.num_streams, cfg.fusion.switch_margin)
        keep = [int(pick[b]) for b in sorted(set(st))]
        kinds = {cands[i].stream: cands[i].kind for i in keep}
        ki = torch.tensor(keep)
        rivals = {}
        if cfg.rival_frames > 0:
            for i in keep:
                if kinds[cands[i].stream] == "init":
                    away = torch.tensor(st) == cands[i].stream
                    away &= ct.facing_differs(q[:, 3], q[i, 3])
                    best = fu.best_of_stream(sc, torch.tensor(st), cands[i].stream, 1, allowed=away)
                    if best:
                        rivals[cands[i].stream] = q[best[0]].clone()
        return Selection([cands[i].stream for i in keep], q[ki], posed.rows(ki), sc[ki], kinds, rivals)

    def _iterate_rows(self, state: lo.GNState, its: list[int], streams: list[int], o: list) -> lo.GNState:
        """Run ``its[i]`` GN iterations on row i of ``state``: all rows together while they last."""
        done = 0
        rows = list(range(len(its)))
        for level in sorted(set(its)):
            n = level - done
            active = [i for i in rows if its[i] >= level]
            if n > 0 and active:
                at = torch.tensor(active)
                tm = lo.stack_templates([self.streams[streams[i]].template for i in active])
                sub = state if len(active) == len(rows) else state.rows(at)
                more = any(its[i] > level for i in active)
                sub = lo.gn_iterate(self.model, tm, sub, [o[i] for i in active], self.config.local, n,
                                    keep_jacobian=more)
                state = sub if len(active) == len(rows) else lo.merge_states(state, sub, at, keep_jacobian=more)
            done = level
        return state

    def _outputs(self, run, obs, final: Selection, clock: StageClock) -> list[TrackResult | None]:
        cfg, B = self.config, self.num_streams
        done, q_final, posed, scores, kinds, _ = final
        row = {b: i for i, b in enumerate(done)}
        rest_pose = named_poses.rest_pose(1, self.model.template.dtype)[0]
        q = torch.stack([q_final[row[b]] if b in row else
                         (self.streams[b].pose if self.streams[b].pose is not None else rest_pose) for b in run])
        smooth = []
        for i, b in enumerate(run):
            s = self.streams[b]
            if kinds.get(b, "lost") != "local":
                s.filter.reset()  # a jump or no track: never drag the old pose along
            smooth.append(s.filter(q[i:i + 1], 1.0 / cfg.fps)[0])
        smooth = torch.stack(smooth)
        tpl = lo.stack_templates([s.template for s in self.streams], run)
        if cfg.smoothing.enabled or len(row) < len(run):
            k, T = self.model.pose_transforms(tpl.rest_joints, smooth)
            joints = k.positions
        else:
            joints, T = posed.joints, posed.transforms
        verts = None
        if cfg.return_vertices:
            verts = self.model.skin(torch.stack([self.streams[b].rest_vertices for b in run]), T)
        results: list[TrackResult | None] = [None] * B
        for i, b in enumerate(run):
            score = float(scores[row[b]]) if b in row else float("nan")
            results[b] = self._result(b, obs[b], smooth[i], joints[i], None if verts is None else verts[i],
                                      kinds.get(b, "lost"), score, b in row, state_pose=q[i],
                                      rival=(final.rivals or {}).get(b))
        clock.lap("output")
        timings = clock.timings()
        return [None if r is None else replace(r, timings=timings) for r in results]

    def _result(self, b, ob, pose, joints_m, verts_m, source, score, tracked,
                state_pose: torch.Tensor | None = None, rival: torch.Tensor | None = None) -> TrackResult:
        """Update stream b's state and build its result from its model-space output pose (31,)
        (smoothed when smoothing is on), joints (J, 3) and vertices (P, 3) or None; the stream
        tracks on from ``state_pose`` (31,), the unfiltered pose (default: ``pose``)."""
        cfg, s = self.config, self.streams[b]
        lost = not tracked
        if tracked:
            tracked_pose = pose if state_pose is None else state_pose
            s.before, s.pose = (s.pose if source == "local" else None), tracked_pose.detach().clone()
            if source != "local":
                s.start_rival(rival)  # a fresh start (or a database pose): a rival only after an init
            s.bad = s.bad + 1 if score > cfg.lost_score else 0
            if s.bad == 0:
                lvl = s.score_level
                s.score_level = score if lvl is None else lvl + 0.1 * (min(score, 2.0 * lvl) - lvl)
            if s.bad >= cfg.lost_after:
                lost = True  # flagged, but the local track goes on next to a lookup on every frame
            s.centre = s.space.to_world(joints_m[0])
        else:
            s.forget_track()
        conf = 0.0 if lost else float(fu.confidence_from_score(torch.tensor(score), cfg.fusion))
        if tracked or s.held is None:
            joints = s.space.to_world(joints_m)
            pose_w = pose.clone()
            pose_w[:3] += joints[0] - joints_m[0]
            v = None if verts_m is None or not tracked else s.space.to_world(verts_m)
        else:
            pose_w, joints, v = s.held.pose, s.held.joints, None
        res = TrackResult(s.frame, pose_w.detach(), joints.detach(), None if v is None else v.detach(), conf, lost,
                          score, source if tracked else "lost", 0 if ob is None else int(ob.points.shape[0]),
                          StageTimings(), s.camera.T_cam_from_world, s.camera_pose.source)
        if tracked:
            s.held = res
        s.frame += 1
        return res


def _plain_tensors(result: TrackResult) -> TrackResult:
    """``result`` with its tensors copied out of inference mode (the tracker runs in
    ``torch.inference_mode``, a fifth cheaper per operation than ``no_grad``; its own tensors
    could not be changed in place or saved for backward by the caller)."""
    return replace(result, **{f: getattr(result, f).clone() for f in ("pose", "joints", "vertices", "T_cam_from_world")
                              if isinstance(getattr(result, f), torch.Tensor)})


def _check_database(database, actor: Actor) -> None:
    from .database import rest_checksum

    if database is None:
        raise TorchtrackError("the tracker needs a pose database (build one with `torchtrack build-db`)")
    if database.actor_name != actor.name or database.actor_checksum != rest_checksum(actor.rest_vertices):
        raise TorchtrackError(f"the pose database was built for actor {database.actor_name!r}, not for "
                              f"{actor.name!r}; build one for this actor")


class Tracker:
    """A single-stream tracker: ``Tracker(model, actor, database, camera, config)``.

    ``step(depth (H, W) metres) -> TrackResult``; ``reset(actor=None, camera=None, database=None)``.
    It is a :class:`BatchTracker` of one stream, so both give the same results.
    """

    batch_class = BatchTracker

    def __init__(self, model, actor: Actor, database, camera: PinholeCamera, config: TrackerConfig = TrackerConfig()):
        self.batch = self.batch_class(model, [actor], [database], [camera], config)

    @property
    def config(self) -> TrackerConfig:
        return self.batch.config

    @property
    def actor(self) -> Actor:
        """The body the tracker poses (the mean body for the baseline)."""
        return self.batch.streams[0].actor

    @property
    def camera_pose(self) -> CameraPose | None:
        """The camera pose in use: given, or estimated from the depth (None before the first frame)."""
        return self.batch.streams[0].camera_pose

    def step(self, depth: torch.Tensor) -> TrackResult:
        return self.batch.step([depth])[0]

    def reset(self, actor: Actor | None = None, camera: PinholeCamera | None = None, database=None) -> None:
        self.batch.reset(0, actor=actor, camera=camera, database=database)
