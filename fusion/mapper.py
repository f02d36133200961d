"""Ingest views into the map: associate, update the factor graph, write one store transaction.

The graph lives in memory and is rebuilt on start-up by replaying the stored views in ingest
order with their stored association decisions, so a map that was closed and reopened continues
exactly as an uninterrupted run would.

Typical use (the demo's picking loop does the same without the CLI)::

    with MapStore("map.sqlite") as store:
        mapper = Mapper(store, session.rig, session="canopy")
        for view in session.views:
            mapper.ingest(view, perceive_view(view, session.rig).observations)
        fruits = store.fruits()
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import CitrusmapError
from pipeline.frames import invert_transform, transform_points
from pipeline.observation import Observation
from pipeline.rig import StereoRig

from .associate import AssociationConfig, MapCandidate, associate
from .graph import LANDMARK_PRIOR_SIGMA, FruitGraph, GraphConfig, GraphError, ObsRecord, RigModel, \
    landmark_link_factor, landmark_prior_factor, observation_factors, pose_prior_factor, rig_model
from .model import CENTRE_BIAS_SIGMA_M, sigma_3d
from .store import MapStore, MapStoreError, cov_to_json, pose_to_json, rig_to_json, same_rig

#: Why an observation was left out of the graph: the code stored in ``observations.reason`` (before
#: a colon; details may follow) and counted in :attr:`IngestResult.reasons`.
REASONS = {
    # action 'rejected' (never associated)
    "not_finite": "a position, covariance or bearing is not finite",
    "too_close": "behind the camera or nearer than min_depth_m",
    "bad_stereo": "stereo pixels, σ, disparity or column correlation invalid",
    "bad_range": "range or its σ not finite/positive",
    "range_too_uncertain": "single-camera range σ above max_range_rel_sigma of the range",
    # action 'ignored' (associated, then not used)
    "move_low_quality": "would move a map fruit, but its quality is below move_min_quality",
    "move_before_pick": "would move a map fruit, but nothing has been picked yet (move_only_after_pick)",
    "on_map_fruit_image": "gates with no fruit but lies on a map fruit's image (bearing_absorb_frac): "
                          "that fruit with its range off",
    "single_low_quality": "single-camera on a stereo rig, gates with no fruit, quality below "
                          "new_statistical_min_quality",
    "single_wide_range": "single-camera in a view with stereo observations, gates with no fruit, "
                         "range σ above new_single_max_rel_sigma of the range",
    "single_near_picked": "single-camera on a stereo rig, gates with no fruit, within "
                          "picked_clear_radius_m of a picked fruit",
    "centre_pair_low_quality": "stereo from the two centres' disparity (no shared edges), gates with no "
                               "fruit, quality below new_centre_pair_min_quality",
    "stereo_wide_range": "stereo, gates with no fruit, its range σ along the line of sight above "
                         "new_stereo_max_rel_sigma of the range",
    # action 'absorbed'
    "at_picked_fruit": "within the association's absorb_radius_m of a picked fruit (its empty place)",
}


@dataclass
class MapperConfig:
    """Map-building policy.

    confirm_views : a tentative fruit is confirmed once seen in this many views …
    confirm_quality : … or by one stereo observation of at least this quality (the counting rule,
        used when ``confirm_sigma_m`` is None).
    confirm_sigma_m : a fruit is confirmed while its reported 3-D σ (√trace of the marginal
        covariance plus the centre-bias floor, :data:`~fusion.model.CENTRE_BIAS_SIGMA_M`) is at most
        this, and tentative otherwise, however many views saw it: confirmed means *placed*.  One
        stereo view of a half-hidden fruit may place it to a centimetre, while views whose
        single-camera ranges agree only to 5–20 cm do not.  None: the counting rule.
    lost_after_misses : a tentative fruit seen in fewer than ``confirm_views`` views, predicted
        visible but not seen this many times, is 'lost'.
    merge_distance_m : two fruits closer than this that were never seen in the same view are merged.
    merge_sigma_m : σ of the tight link that merges them.
    epoch_link_sigma_m : σ of the loose link from a moved fruit's old landmark to its new one.
    default_radius_m : fruit radius used when observations give none.
    landmark_prior_sigma_m : σ of the weak prior every new landmark gets at its initial estimate
        (keeps the system determinate; see :mod:`fusion.graph`).  A map keeps the value it was
        started with.
    max_range_rel_sigma : a statistical observation whose range σ / range exceeds this is
        rejected (stored, no factor): at 20 % it cannot tell a fruit's depth from its
        neighbours', and it widens the gate so much that it matches anything.
    min_depth_m : observations closer than this to the camera (or behind it) are rejected.
    new_statistical_min_quality : on a stereo rig, a statistical or dense observation with no
        right detection (no right match) starts a new fruit only with at least this quality;
        below it, it may still match an existing fruit.  Low-quality single-camera detections
        are mostly false ones (phantoms).
    move_min_quality : a fruit is moved (new epoch) only by an observation of at least this
        quality; a poorer one that fits no fruit but lies within the move radius of one is
        ignored (stored, no factor).  Fits of half-hidden fruit are often 5–10 cm off (simulated
        canopy: 12–30 % of observations below quality 0.7 are > 8 cm off, ≤ 7 % above), and one
        of them must not drag a well-mapped fruit away.
    move_only_after_pick : a fruit moves only once the robot has picked something (branches
        spring back when load is removed; the tree is static until then).  Before any pick, an
        observation that would move a fruit is ignored (stored, no factor): in a static scan it
        is a wrong fit, not a moved fruit (simulated exp4: a quality-0.88 stereo fit 36 mm off
        moved a fruit there).  False: fruit may move at any time (a tree re-scanned days later).
    bearing_absorb_frac : an observation that matches no fruit is not a new fruit when its
        left-image centre lies within this fraction of a live map fruit's predicted image radius
        of that fruit's predicted centre: it is that fruit with a range far off (0: off).
    bearing_absorb_skip_edge_stereo : ``bearing_absorb_frac`` leaves out stereo observations whose
        disparity came from the shared silhouette edges (``stereo_rho`` set): their range is
        measured, so one that fits no fruit on a map fruit's image is another fruit, in front of
        or behind it (development canopy seeds: of 13 such estimates ignored, 10 lay within 2 cm of
        a true fruit, 7 of them of 6 fruit the map then missed, and 3 were phantoms).
    bearing_absorb_stereo_tentative : False: ``bearing_absorb_frac`` lets only *confirmed* fruit
        absorb a stereo observation.  A tentative fruit rests on one view, often a partial fit
        placed 5–9 cm off; a later stereo observation on its image that fits no fruit is then
        most often the fruit itself, well measured (development canopy seeds: of 6 absorbed by
        a tentative fruit, 4 lay within 2 cm of a true fruit the map missed, among them two of
        quality 0.81 and 0.86 of a fully visible fruit).  It starts a fruit of its own.
    new_centre_pair_min_quality : a stereo observation whose disparity is its two centres' (the
        silhouettes share no usable edges, so ``stereo_rho`` is None) starts a new fruit only with at
        least this quality; below it, it may still match a fruit the map has (None: no such limit).
        Such a pair is two partial fits, or two different fruit: on the development canopy seeds
        21–26 and 31–36, 26 of 155 centre-pair estimates lay within 2 cm of a fruit and 92 more
        than 5 cm off (edge-disparity pairs: 685 and 12 of 700), and most of the maps' phantoms
        were started by one.  At 0.6 the development maps found 287 of 333 half-visible fruit
        against 293 and held 17 false fruit against 35.  Off by default: over the 16 demo seeds
        the arm found 81 places empty against 99, but seed 7 left a fruit and on seed 1 a picked
        fruit came back (docs/fusion-log.md, "Centre pairs start no fruit").
    new_single_max_rel_sigma : in a view with stereo observations, a single-camera observation
        (statistical or dense, no right match) whose range σ exceeds this fraction of its range
        starts no new fruit; it may still match one the map has (None: no such limit).  Such a
        range places a fruit only to 10–30 cm, and a stereo rig sees a real fruit again, better:
        at 0.1 the development canopy maps lost 17 fruit, 15 of them phantoms (the reported
        canopy sessions 8, 6 of them phantoms).  Views without stereo observations (the
        statistical method alone) are left alone, since no better measurement is coming there
        (exp4, statistical method: fused depth error 1.08 %, against 1.47 % with the rule there).
    new_stereo_max_rel_sigma : the same rule for stereo observations: one whose range σ along its
        line of sight (from its covariance) exceeds this fraction of its range starts no new
        fruit; it may still match one the map has (None: no such limit).  With the pipeline's
        honest σ for pairs that share no silhouette edge (``NoiseModel.fallback_gain``) these are
        the pairs of two partial fits, whose centres' disparity is a median 82 mm off: on the
        canopy sessions, the fruit such a pair alone started had a σ of 10–20 cm, whether or not
        it happened to land within 4 cm of a fruit. With ``fallback_gain`` 1.0 and 0.1 here the
        canopy maps' false fruit fall from 71 to 34 (found 612 → 598 of 691), but the demo then
        picked 1019 of 1024 fruit on seeds 1–32, against 1022 with ``fallback_gain`` alone (the
        default since) and 1021 with neither, so this rule stays opt-in (docs/fusion-log.md, "Honest
        σ for stereo pairs, and no fruit from a range it does not know").
    picked_clear_radius_m : on a stereo rig, an observation without a right-image match
        (statistical or dense) does not start a new fruit within this distance of a picked fruit.
        The picked fruit's neighbours have just moved and are seen around its empty place, and a
        single-camera range of a partly hidden fruit is often 5–10 cm off, so such an estimate
        there is a neighbour, not a new fruit (demo seed 7 with dense estimates: a statistical
        estimate 5 cm from a picked fruit started a phantom that a dense one then confirmed).  A
        stereo observation still can: a fruit that was hidden behind the picked one.  0: off.
    """

    association: AssociationConfig = field(default_factory=AssociationConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    confirm_views: int = 2
    confirm_quality: float = 0.8
    lost_after_misses: int = 3
    merge_distance_m: float = 0.025
    merge_sigma_m: float = 1e-4
    epoch_link_sigma_m: float = 0.1
    default_radius_m: float = 0.041
    landmark_prior_sigma_m: float = LANDMARK_PRIOR_SIGMA
    max_range_rel_sigma: float = 0.2
    min_depth_m: float = 0.05
    new_statistical_min_quality: float = 0.4
    new_single_max_rel_sigma: float | None = 0.1
    move_min_quality: float = 0.7
    move_only_after_pick: bool = True
    bearing_absorb_frac: float = 0.5
    picked_clear_radius_m: float = 0.08
    confirm_sigma_m: float | None = None
    bearing_absorb_skip_edge_stereo: bool = False
    bearing_absorb_stereo_tentative: bool = False
    new_centre_pair_min_quality: float | None = None
    new_stereo_max_rel_sigma: float | None = None


#: mean semi-axis, (a + b + c) / 3, of the fruit the distances of :class:`MapperConfig` and
#: :class:`~fusion.associate.AssociationConfig` are set for: the thesis's 44.5 / 44.5 / 37.5 mm
#: (``pipeline.estimate.FruitModel``'s default)
THESIS_MEAN_SEMI_AXIS_M = (0.0445 + 0.0445 + 0.0375) / 3

#: the distances that are neighbour spacings or fruit sizes, and so scale with the fruit
#: (:func:`for_fruit_size`): MapperConfig fields, then AssociationConfig fields
FRUIT_SIZED_FIELDS = ("merge_distance_m", "default_radius_m", "picked_clear_radius_m")
FRUIT_SIZED_ASSOCIATION_FIELDS = ("move_radius_m", "absorb_radius_m")


def for_fruit_size(config: MapperConfig, mean_semi_axis_m: float | None) -> MapperConfig:
    """``config`` for fruit of mean semi-axis ``mean_semi_axis_m`` (metres; a session's ``fruit``
    key, :attr:`pipeline.session.FruitPrior.mean_semi_axis_m`).

    The distances of :data:`FRUIT_SIZED_FIELDS` and :data:`FRUIT_SIZED_ASSOCIATION_FIELDS` are set
    for the thesis's fruit; they are multiplied by ``mean_semi_axis_m`` /
    :data:`THESIS_MEAN_SEMI_AXIS_M`.  Of 30 / 27 mm fruit that touch, centres are 6 cm apart, and
    the 6 cm move radius takes an unmapped neighbour of a mapped fruit for that fruit moved (before
    any pick: ignored).  σ's (``model_sigma_m``, the centre-bias floor) are left as they are.
    ``mean_semi_axis_m`` None, or the thesis's size, returns ``config`` itself.
    """
    import dataclasses

    if mean_semi_axis_m is None:
        return config
    if not mean_semi_axis_m > 0:
        raise ValueError(f"mean_semi_axis_m must be positive, got {mean_semi_axis_m!r}")
    scale = float(mean_semi_axis_m) / THESIS_MEAN_SEMI_AXIS_M
    if abs(scale - 1.0) < 1e-9:
        return config
    association = dataclasses.replace(config.association, **{
        name: scale * getattr(config.association, name) for name in FRUIT_SIZED_ASSOCIATION_FIELDS})
    return dataclasses.replace(config, association=association,
                               **{name: scale * getattr(config, name) for name in FRUIT_SIZED_FIELDS})


@dataclass
class IngestResult:
    """What one :meth:`Mapper.ingest` did."""

    view_id: str
    skipped: bool = False
    n_observations: int = 0
    matched: int = 0
    new: int = 0
    moved: int = 0
    absorbed: int = 0
    merged: int = 0
    rejected: int = 0
    ignored: int = 0
    seconds: float = 0.0
    update_seconds: float = 0.0
    reasons: dict[str, int] = field(default_factory=dict)  # REASONS code → observations left out for it


@dataclass
class _Fruit:
    id: str
    landmark: int
    status: str
    epoch: int
    first_seen: str
    last_seen: str
    views: set[int]
    radius_sum: float
    radius_n: int
    n_missed: int
    position: np.ndarray
    covariance: np.ndarray
    picked_at: float | None = None
    cov_text: str | None = None  # JSON of ``covariance`` as last written, reset when it changes

    @property
    def radius(self) -> float:
        return self.radius_sum / self.radius_n if self.radius_n else 0.0


def _fruit_number(fid: str) -> int:
    m = re.search(r"(\d+)$", fid)
    return int(m.group(1)) if m else 0


def _range_rel_sigma(o: Observation) -> float:
    """1-σ of an observation's range along its line of sight (from its left-frame covariance),
    over the range."""
    p = np.asarray(o.p_left, float)
    r = float(np.linalg.norm(p))
    u = p / r
    return float(np.sqrt(max(float(u @ np.asarray(o.cov_left, float) @ u), 0.0))) / r


# one observation per left detection: stereo, else dense stereo of its pixels, else statistical
_METHOD_RANK = {"stereo": 2, "dense": 1, "statistical": 0}


def _record_from_row(row) -> ObsRecord:
    (view_idx, landmark, method, bu, bv, bs, sul, sur, sv, ssul, ssur, ssv, rm, rs, rho) = row
    stereo = None if sul is None else np.array([sul, sur, sv])
    stereo_sigma = None if ssul is None else np.array([ssul, ssur, ssv])
    return ObsRecord(view_idx, landmark, method, np.array([bu, bv]), bs, stereo, stereo_sigma, rm, rs, rho)


#: how often a view is fused again when other processes keep committing to the same map first
MAX_INGEST_ATTEMPTS = 5


class _MapChanged(Exception):
    """Another process committed to the map while this view was being fused."""


class RigMismatchError(MapStoreError):
    """The rig given for a session is not the one the map holds for it."""


class FusionError(CitrusmapError):
    """A view could not be fused; the map is unchanged (the view's transaction was rolled back)
    and the caller may skip the view."""


class Mapper:
    """Incremental fruit map over a :class:`MapStore`.

    Parameters
    ----------
    store : the open map.
    rig : the session's rig (needed the first time a session is ingested; later read from the map).
    config : :class:`MapperConfig`.
    session : name of the session the views belong to (view ids are unique within it).
    """

    def __init__(self, store: MapStore, rig: StereoRig | None = None, config: MapperConfig | None = None,
                 session: str = "default"):
        self.store = store
        self.config = config or MapperConfig()
        self.session = session
        stored = store.session_rig(session)
        if rig is not None and stored is not None and not same_rig(rig, stored):
            # the stored views' observations are re-read through the stored rig; another one would
            # move every fruit already mapped
            raise RigMismatchError(f"{store.path}: the rig given for session '{session}' differs from the one "
                                   f"the map holds for it; a changed calibration is a new session")
        self.rig = rig if rig is not None else stored
        self._models: dict[str, RigModel] = {}
        self._rebuild()

    # -- start-up -------------------------------------------------------------------------
    def _model(self, session: str) -> RigModel:
        if session not in self._models:
            rig = self.rig if session == self.session and self.rig is not None else self.store.session_rig(session)
            if rig is None:
                raise MapStoreError(f"{self.store.path}: session '{session}' has no rig; pass the rig to Mapper")
            self._models[session] = rig_model(rig)
        return self._models[session]

    def _rebuild(self) -> None:
        """Replay every stored view into a fresh graph and load the fruits' state, all from one
        snapshot of the file (another process may commit meanwhile: its views come next time)."""
        db = self.store.db
        db.execute("BEGIN")  # a read transaction: in WAL mode it sees one state of the file throughout
        try:
            self._replay(db)
        finally:
            db.execute("COMMIT")

    def _replay(self, db) -> None:
        self.graph = FruitGraph(self.config.graph)
        self._view_index = {}
        views = db.execute("SELECT idx, session, view_id, reported_pose, sigma_t, sigma_r FROM views ORDER BY idx").fetchall()
        stored_prior = self.store.get_meta("landmark_prior_sigma")
        if stored_prior is not None:
            self._landmark_prior = float(stored_prior) if float(stored_prior) > 0 else None
        else:  # a map made before landmark priors replays without them
            self._landmark_prior = None if views else (self.config.landmark_prior_sigma_m or None)
        for idx, session, view_id, reported, st, sr in views:
            self._view_index[idx] = view_id
            model = self._model(session)
            records = [_record_from_row(r) for r in db.execute(
                "SELECT view_idx, landmark, method, bearing_u, bearing_v, bearing_sigma, stereo_ul, stereo_ur, "
                "stereo_v, stereo_sul, stereo_sur, stereo_sv, range_m, range_sigma, stereo_rho FROM observations "
                "WHERE view_idx=? AND landmark IS NOT NULL ORDER BY id", (idx,))]
            new_points = {j: np.array([x, y, z]) for j, x, y, z in db.execute(
                "SELECT idx, x, y, z FROM landmarks WHERE created_view=? ORDER BY idx", (idx,))}
            links = db.execute("SELECT stage, a, b, sigma FROM links WHERE view_idx=? ORDER BY id", (idx,)).fetchall()
            T = np.array(json.loads(reported)).reshape(4, 4)
            self._apply(idx, T, st, sr, records, new_points, [l[1:] for l in links if l[0] == 0], model)
            merges = [l[1:] for l in links if l[0] == 1]
            if merges:
                self.graph.update([landmark_link_factor(a, b, s) for a, b, s in merges], {}, {})
        self._load_fruits()

    def _load_fruits(self) -> None:
        db = self.store.db
        self.fruits: dict[str, _Fruit] = {}
        views_of: dict[str, set[int]] = {}
        radius: dict[str, tuple[float, int]] = {}
        for fid, v, r in db.execute(
                "SELECT l.fruit_id, o.view_idx, o.radius FROM observations o JOIN landmarks l ON o.landmark=l.idx"):
            views_of.setdefault(fid, set()).add(v)
            if r is not None:
                s, n = radius.get(fid, (0.0, 0))
                radius[fid] = (s + r, n + 1)
        for row in db.execute("SELECT id, x, y, z, cov, status, first_seen, last_seen, epoch, landmark, "
                              "n_missed, picked_at FROM fruits ORDER BY id"):
            fid = row[0]
            s, n = radius.get(fid, (0.0, 0))
            self.fruits[fid] = _Fruit(fid, row[9], row[5], row[8], row[6], row[7], views_of.get(fid, set()), s, n,
                                      row[10], np.array(row[1:4]), np.array(json.loads(row[4])).reshape(3, 3),
                                      row[11])
        self._next_fruit = int(self.store.get_meta("next_fruit", "1"))
        self._next_landmark = int(self.store.get_meta("next_landmark", "0"))
        self._next_view = int(self.store.get_meta("next_view", "0"))

    # -- graph ----------------------------------------------------------------------------
    def _apply(self, idx: int, world_T_left: np.ndarray, sigma_t, sigma_r, records: list[ObsRecord],
               new_points: dict[int, np.ndarray], epoch_links, model: RigModel) -> None:
        """The one ISAM2 update of a view (same code on ingest and on replay, so both agree)."""
        factors = [pose_prior_factor(idx, world_T_left, sigma_t, sigma_r)]
        for rec in records:
            factors += observation_factors(rec, model, self.config.graph.huber_k)
        factors += [landmark_link_factor(a, b, s) for a, b, s in epoch_links]
        if self._landmark_prior is not None:
            factors += [landmark_prior_factor(j, p, self._landmark_prior) for j, p in sorted(new_points.items())]
        self.graph.update(factors, {idx: world_T_left}, dict(sorted(new_points.items())))

    # -- ingest ---------------------------------------------------------------------------
    def ingest(self, view, observations: list[Observation], on_before_commit=None) -> IngestResult:
        """Add one view and its observations to the map, in one store transaction.

        Another process may write to the same map file between two ingests (a second
        ``citrusmap map``, a ``citrusmap pick``).  Before each view the mapper reloads its state
        when the file has views it has not seen, and if another process commits while this view
        is being fused, the view is fused again on the new state (up to a few times).

        Parameters
        ----------
        view : a :class:`pipeline.session.View` (id, reported ``world_T_left``, ``pose_sigma``, ``stamp``).
        observations : perception's observations of that view; when a detection has both a stereo and a
            statistical observation the stereo one is used.
        on_before_commit : optional callable run inside the transaction just before COMMIT (tests and
            progress hooks).

        Returns
        -------
        IngestResult ; ``skipped`` is True (and nothing changed) when the view was already in the map.
        """
        for _ in range(MAX_INGEST_ATTEMPTS):
            try:
                return self._ingest_once(view, observations, on_before_commit)
            except _MapChanged:
                continue  # another process committed first: fused again on the map it left
        raise FusionError(f"{self.store.path}: view '{view.id}' not fused: other processes kept writing to "
                          f"the map ({MAX_INGEST_ATTEMPTS} tries); the map is unchanged by it")

    def _sync_with_store(self) -> None:
        """Reload the graph and the fruits when another process has added views since."""
        if int(self.store.get_meta("next_view", "0")) != self._next_view:
            self._rebuild()

    def _ingest_once(self, view, observations: list[Observation], on_before_commit=None) -> IngestResult:
        t0 = time.perf_counter()
        self._sync_with_store()
        if self.store.has_view(self.session, view.id):
            return IngestResult(view.id, skipped=True)
        if self.rig is None:
            raise CitrusmapError(f"{self.store.path}: session '{self.session}' is new to this map; "
                                 f"Mapper needs its rig")
        cfg = self.config
        model = self._model(self.session)
        sigma_t = None if view.pose_sigma is None else float(view.pose_sigma.t)
        sigma_r = None if view.pose_sigma is None else float(view.pose_sigma.r)
        world_T_left = np.asarray(view.world_T_left, float)
        if not np.all(np.isfinite(world_T_left)):
            raise CitrusmapError(f"view '{view.id}': pose is not finite")
        # Someone may have picked fruit since the last view (another process, the CLI).
        for fid, status in self.store.fruit_status().items():
            if fid in self.fruits:
                self.fruits[fid].status = status

        obs, rejected = self._select(observations)
        idx = self._next_view
        result = IngestResult(view.id, n_observations=len(obs), rejected=len(rejected))
        fruit_list = list(self.fruits.values())
        candidates = [MapCandidate(f.id, f.position, f.covariance, f.status) for f in fruit_list]
        assoc = associate(np.array([o.p_world for o in obs]).reshape(-1, 3),
                          np.array([o.cov_world for o in obs]).reshape(-1, 3, 3), candidates, world_T_left,
                          sigma_t, sigma_r, np.asarray(self.rig.left.K), model.width, model.height, cfg.association)

        # Decisions → landmarks, links, records (in observation order, the replay order).
        action: dict[int, tuple[str, int | None, str | None]] = {}
        why: dict[int, str] = {}  # observation index → REASONS code (and details) when left out
        new_points: dict[int, np.ndarray] = {}
        new_landmarks: list[tuple[int, str, int]] = []   # (idx, fruit id, epoch)
        epoch_links: list[tuple[int, int, float]] = []
        new_fruits: list[_Fruit] = []
        touched: dict[str, _Fruit] = {}
        for k, m in assoc.matches:
            f = fruit_list[m]
            action[k] = ("match", f.landmark, f.id)
            touched[f.id] = f
        moved = []
        picked_at = np.array([f.position for f in fruit_list if f.status == "picked"]).reshape(-1, 3)
        for k, m in assoc.moved:
            if obs[k].quality < cfg.move_min_quality or (cfg.move_only_after_pick and not len(picked_at)):
                action[k] = ("ignored", None, None)
                why[k] = "move_low_quality" if obs[k].quality < cfg.move_min_quality else "move_before_pick"
                result.ignored += 1
                continue
            moved.append((k, m))
            f = fruit_list[m]
            j = self._next_landmark
            self._next_landmark += 1
            new_points[j] = obs[k].p_world
            epoch_links.append((f.landmark, j, cfg.epoch_link_sigma_m))
            new_landmarks.append((j, f.id, f.epoch + 1))
            action[k] = ("move", j, f.id)
            touched[f.id] = f
        for k in assoc.absorbed:
            action[k] = ("absorbed", None, None)
            why[k] = "at_picked_fruit"
        stereo_rig = self.rig.right is not None
        on_fruit = self._on_map_fruit(obs, assoc.new, fruit_list, world_T_left)
        # a view with stereo observations (or dense ones standing in for matched pairs): the
        # stereo method is in use, so a fruit seen only by a wide single-camera range now will be
        # measured better from another view
        stereo_view = any(o.both_cameras for o in obs)
        for k in assoc.new:
            # a detection on a map fruit's image is that fruit with its range far off; a poor
            # single-camera one is most likely a phantom, and so is one beside a picked fruit
            # (a dense estimate standing in for a matched pair keeps its right detection: a pair)
            single = stereo_rig and not obs[k].both_cameras
            if k in on_fruit:
                why[k] = "on_map_fruit_image"
            elif single and obs[k].quality < cfg.new_statistical_min_quality:
                why[k] = "single_low_quality"
            elif obs[k].method == "stereo" and obs[k].stereo_rho is None \
                    and cfg.new_centre_pair_min_quality is not None \
                    and obs[k].quality < cfg.new_centre_pair_min_quality:
                why[k] = "centre_pair_low_quality"
            elif obs[k].method == "stereo" and cfg.new_stereo_max_rel_sigma is not None \
                    and _range_rel_sigma(obs[k]) > cfg.new_stereo_max_rel_sigma:
                why[k] = "stereo_wide_range"
            elif single and stereo_view and cfg.new_single_max_rel_sigma is not None \
                    and obs[k].range_m is not None \
                    and obs[k].range_sigma_m > cfg.new_single_max_rel_sigma * obs[k].range_m:
                why[k] = "single_wide_range"
            elif single and len(picked_at) and np.min(np.linalg.norm(picked_at - obs[k].p_world, axis=1)) \
                    < cfg.picked_clear_radius_m:
                why[k] = "single_near_picked"
            if k in why:
                action[k] = ("ignored", None, None)
                result.ignored += 1
                continue
            j = self._next_landmark
            self._next_landmark += 1
            fid = f"F{self._next_fruit:04d}"
            self._next_fruit += 1
            new_points[j] = obs[k].p_world
            new_landmarks.append((j, fid, 0))
            f = _Fruit(fid, j, "tentative", 0, view.id, view.id, set(), 0.0, 0, 0, obs[k].p_world, obs[k].cov_world)
            new_fruits.append(f)
            action[k] = ("new", j, fid)
            touched[fid] = f
        records = [ObsRecord(idx, action[k][1], o.method, o.bearing_px, o.bearing_sigma_px, o.stereo_px,
                             o.stereo_sigma_px, o.range_m, o.range_sigma_m, o.stereo_rho)
                   for k, o in enumerate(obs) if action[k][1] is not None]

        # Work on copies so a failure before COMMIT leaves the in-memory state untouched.
        t1 = time.perf_counter()
        try:
            self._apply(idx, world_T_left, sigma_t, sigma_r, records, new_points, epoch_links, model)
            result.update_seconds = time.perf_counter() - t1
            for f in new_fruits:
                self.fruits[f.id] = f
            for (k, m) in moved:
                f = fruit_list[m]
                f.landmark = action[k][1]
                f.epoch += 1
            for k, o in enumerate(obs):
                kind, j, fid = action[k]
                if fid is None:
                    continue
                f = self.fruits[fid]
                f.views.add(idx)
                f.last_seen = view.id
                f.n_missed = 0
                r = self._radius(o)
                if r is not None:
                    f.radius_sum += r
                    f.radius_n += 1
                if cfg.confirm_sigma_m is None and f.status == "tentative" and (len(f.views) >= cfg.confirm_views or (
                        o.method == "stereo" and o.quality >= cfg.confirm_quality)):
                    f.status = "confirmed"
            # Missed: predicted visible, active, not seen in this view.
            for m, f in enumerate(fruit_list):
                if assoc.visible[m] and f.status in ("tentative", "confirmed") and f.id not in touched:
                    f.n_missed += 1
                    if f.status == "tentative" and len(f.views) < cfg.confirm_views \
                            and f.n_missed >= cfg.lost_after_misses:
                        f.status = "lost"
            self._refresh_estimates(touched.values())
            merged, merge_links = self._merge_duplicates(touched.values())
            if merge_links:
                self.graph.update([landmark_link_factor(a, b, s) for a, b, s in merge_links], {}, {})
                self._refresh_estimates([self.fruits[k] for k, _ in merged])
            if cfg.confirm_sigma_m is not None:
                for f in list(touched.values()) + [self.fruits[k] for k, _ in merged if k in self.fruits]:
                    if f.id in self.fruits and f.status in ("tentative", "confirmed"):
                        f.status = "confirmed" if self._localised(f) else "tentative"
            result.merged = len(merged)
            result.matched, result.moved = len(assoc.matches), len(moved)
            result.absorbed = len(assoc.absorbed)
            result.new = sum(1 for k in assoc.new if action[k][0] == "new")
            for o, reason in rejected:  # kept for the record (a non-finite one cannot be stored)
                if reason.startswith("not_finite"):
                    continue
                action[len(obs)] = ("rejected", None, None)
                why[len(obs)] = reason
                obs.append(o)
            for reason in list(why.values()) + [r for _, r in rejected if r.startswith("not_finite")]:
                code = reason.split(":")[0]
                result.reasons[code] = result.reasons.get(code, 0) + 1
            self._write(idx, view, world_T_left, sigma_t, sigma_r, obs, action, why, new_landmarks, new_points,
                        epoch_links, merge_links, merged, on_before_commit)
        except BaseException as exc:
            # The graph or the fruit state may hold this view while the store does not: rebuild.
            self._rebuild()
            if isinstance(exc, GraphError):
                raise FusionError(f"view '{view.id}' ({len(obs)} observations) could not be fused and was "
                                  f"skipped, the map is unchanged: {exc}") from exc
            raise
        self._view_index[idx] = view.id
        result.seconds = time.perf_counter() - t0
        return result

    def _on_map_fruit(self, obs, candidates_idx, fruit_list, world_T_left) -> set[int]:
        """Indices (of ``candidates_idx``) of observations whose left-image centre lies within
        ``bearing_absorb_frac`` of a live map fruit's predicted image radius of its predicted
        centre."""
        frac = self.config.bearing_absorb_frac
        live = [f for f in fruit_list if f.status in ("tentative", "confirmed")]
        if self.config.bearing_absorb_skip_edge_stereo:  # their range is measured (stereo_rho set)
            candidates_idx = [k for k in candidates_idx
                              if not (obs[k].method == "stereo" and obs[k].stereo_rho is not None)]
        if frac <= 0 or not live or not candidates_idx:
            return set()
        cam = self.rig.left
        p = transform_points(invert_transform(world_T_left), np.array([f.position for f in live]).reshape(-1, 3))
        ahead = p[:, 2] > self.config.min_depth_m
        if not ahead.any():
            return set()
        uv = cam.project(p[ahead], distort=False)  # ideal pixels, as the observations' bearings
        radius = np.array([f.radius or self.config.default_radius_m for f, a in zip(live, ahead) if a])
        r_px = 0.5 * (cam.fx + cam.fy) * radius / p[ahead, 2]
        confirmed = np.array([f.status == "confirmed" for f, a in zip(live, ahead) if a])
        out = set()
        for k in candidates_idx:
            on = np.hypot(*(uv - np.asarray(obs[k].bearing_px, float)).T) < frac * r_px
            # a pair measures its range: only a confirmed fruit takes it in so
            if obs[k].both_cameras and not self.config.bearing_absorb_stereo_tentative:
                on &= confirmed
            if on.any():
                out.add(k)
        return out

    def _select(self, observations: list[Observation]) -> tuple[list[Observation], list[tuple[Observation, str]]]:
        """One valid observation per left detection (stereo, else dense, else statistical), and the
        rejected ones with the reason: degenerate observations never reach the graph."""
        best: dict[int, Observation] = {}
        rejected: dict[int, tuple[Observation, str]] = {}
        for o in observations:
            why = self._invalid(o)
            if why is not None:
                rejected.setdefault(o.det_id, (o, why))
                continue
            cur = best.get(o.det_id)
            if cur is None or _METHOD_RANK.get(o.method, 0) > _METHOD_RANK.get(cur.method, 0):
                best[o.det_id] = o
        return [best[k] for k in sorted(best)], [rejected[k] for k in sorted(rejected) if k not in best]

    def _invalid(self, o: Observation) -> str | None:
        """Why ``o`` must not enter the graph (a :data:`REASONS` code, details after a colon), or None."""
        cfg = self.config

        def finite(*xs):
            return all(x is not None and np.all(np.isfinite(np.asarray(x, float))) for x in xs)

        if not finite(o.p_world, o.cov_world, o.p_left, o.bearing_px, o.bearing_sigma_px) or o.bearing_sigma_px <= 0:
            return "not_finite"
        if float(o.p_left[2]) < cfg.min_depth_m:
            return "too_close: behind or nearer than min_depth_m"
        if o.method == "stereo":
            if not finite(o.stereo_px, o.stereo_sigma_px) or np.any(np.asarray(o.stereo_sigma_px) <= 0):
                return "bad_stereo: pixels or σ not finite/positive"
            if float(o.stereo_px[0] - o.stereo_px[1]) <= 0:
                return "bad_stereo: non-positive disparity"
            if o.stereo_rho is not None and not (np.isfinite(o.stereo_rho) and abs(o.stereo_rho) < 1.0):
                return "bad_stereo: column correlation not in (−1, 1)"
        else:
            if o.range_m is not None:
                if not finite(o.range_m, o.range_sigma_m) or o.range_m <= 0 or o.range_sigma_m <= 0:
                    return "bad_range: range or σ not finite/positive"
                if o.range_sigma_m > cfg.max_range_rel_sigma * o.range_m:
                    return f"range_too_uncertain: σ {o.range_sigma_m:.3f} m > {cfg.max_range_rel_sigma:.0%} of {o.range_m:.3f} m"
        return None

    def _radius(self, o: Observation) -> float | None:
        """Fruit radius from the silhouette's mean semi-axis and the estimated depth."""
        try:
            a = float(np.mean(o.left.semi_axes))
            z = float(o.p_left[2])
        except (AttributeError, TypeError, ValueError):
            return None
        fx = float(self.rig.left.K[0, 0])
        r = a * z / fx
        return r if np.isfinite(r) and 0.005 < r < 0.2 else None

    def _localised(self, f: "_Fruit") -> bool:
        """Whether the fruit's reported 3-D σ (marginal plus the centre-bias floor) is within
        ``confirm_sigma_m``."""
        return sigma_3d(f.covariance + CENTRE_BIAS_SIGMA_M ** 2 * np.eye(3)) <= self.config.confirm_sigma_m

    def _refresh_estimates(self, touched) -> None:
        """All positions from the estimate; covariances only for the fruits this view touched."""
        for f in self.fruits.values():
            if self.graph.has_point(f.landmark):
                f.position = self.graph.point(f.landmark)
        touched = [f for f in touched if f.id in self.fruits and self.graph.has_point(f.landmark)]
        covariances = self.graph.point_covariances([f.landmark for f in touched])
        for f in touched:
            f.covariance = covariances[f.landmark]
            f.cov_text = None

    def _merge_duplicates(self, touched) -> tuple[list[tuple[str, str]], list[tuple[int, int, float]]]:
        """Merge pairs of active fruits closer than ``merge_distance_m`` never seen in one view.

        Returns (kept id, removed id) pairs and the tight links to add.
        """
        cfg = self.config
        active = [f for f in self.fruits.values() if f.status in ("tentative", "confirmed")]
        merged: list[tuple[str, str]] = []
        links: list[tuple[int, int, float]] = []
        gone: set[str] = set()
        if not active:
            return merged, links
        active_pos = np.array([g.position for g in active])
        for f in sorted(touched, key=lambda f: f.id):
            if f.id in gone or f.status not in ("tentative", "confirmed"):
                continue
            near = np.flatnonzero(np.linalg.norm(active_pos - f.position, axis=1) < cfg.merge_distance_m)
            for g in (active[n] for n in near):
                if g.id == f.id or g.id in gone or f.id in gone or (f.views & g.views):
                    continue
                keep, drop = (f, g) if _fruit_number(f.id) < _fruit_number(g.id) else (g, f)
                links.append((keep.landmark, drop.landmark, cfg.merge_sigma_m))
                keep.views |= drop.views
                keep.radius_sum += drop.radius_sum
                keep.radius_n += drop.radius_n
                keep.n_missed = min(keep.n_missed, drop.n_missed)
                if drop.status == "confirmed" or len(keep.views) >= cfg.confirm_views:
                    keep.status = "confirmed"
                gone.add(drop.id)
                merged.append((keep.id, drop.id))
        for _, d in merged:
            del self.fruits[d]
        return merged, links

    # -- store ----------------------------------------------------------------------------
    def _write(self, idx, view, world_T_left, sigma_t, sigma_r, obs, action, why, new_landmarks, new_points,
               epoch_links, merge_links, merged, on_before_commit) -> None:
        db = self.store.db
        now = time.time()
        with self.store.transaction():
            # under the write lock: if another process committed since this view was fused, its
            # counters and decisions are stale (landmark and view numbers would collide)
            if int(self.store.get_meta("next_view", "0")) != idx:
                raise _MapChanged
            if db.execute("SELECT 1 FROM sessions WHERE name=?", (self.session,)).fetchone() is None:
                db.execute("INSERT INTO sessions(name, rig, created_at) VALUES (?, ?, ?)",
                           (self.session, rig_to_json(self.rig), now))
            db.execute("INSERT INTO views(idx, session, view_id, reported_pose, fused_pose, sigma_t, sigma_r, stamp, "
                       "ingested_at, n_observations) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                       (idx, self.session, view.id, pose_to_json(world_T_left), None, sigma_t, sigma_r,
                        getattr(view, "stamp", None), now, len(obs)))
            for j, fid, epoch in new_landmarks:
                p = new_points[j]
                db.execute("INSERT INTO landmarks(idx, fruit_id, epoch, created_view, x, y, z) VALUES (?,?,?,?,?,?,?)",
                           (j, fid, epoch, idx, float(p[0]), float(p[1]), float(p[2])))
            for a, b, s in epoch_links:
                db.execute("INSERT INTO links(view_idx, stage, a, b, sigma, kind) VALUES (?, 0, ?, ?, ?, 'epoch')",
                           (idx, a, b, s))
            for a, b, s in merge_links:
                db.execute("INSERT INTO links(view_idx, stage, a, b, sigma, kind) VALUES (?, 1, ?, ?, ?, 'merge')",
                           (idx, a, b, s))
            for keep, drop in merged:
                db.execute("UPDATE landmarks SET fruit_id=? WHERE fruit_id=?", (keep, drop))
                db.execute("UPDATE observations SET fruit_id=? WHERE fruit_id=?", (keep, drop))
                db.execute("DELETE FROM fruits WHERE id=?", (drop,))
            for k, o in enumerate(obs):
                kind, j, fid = action[k]
                fid = next((keep for keep, drop in merged if drop == fid), fid)
                st = o.stereo_px if o.stereo_px is not None else [None] * 3
                ss = o.stereo_sigma_px if o.stereo_sigma_px is not None else [None] * 3
                db.execute(
                    "INSERT INTO observations(view_idx, det_id, method, action, landmark, fruit_id, bearing_u, "
                    "bearing_v, bearing_sigma, stereo_ul, stereo_ur, stereo_v, stereo_sul, stereo_sur, stereo_sv, "
                    "range_m, range_sigma, px, py, pz, cov, quality, radius, stereo_rho, reason) "
                    "VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
                    (idx, int(o.det_id), o.method, kind, j, fid, float(o.bearing_px[0]), float(o.bearing_px[1]),
                     float(o.bearing_sigma_px), *(None if x is None else float(x) for x in st),
                     *(None if x is None else float(x) for x in ss),
                     None if o.range_m is None else float(o.range_m),
                     None if o.range_sigma_m is None else float(o.range_sigma_m),
                     *(float(x) for x in o.p_world), cov_to_json(o.cov_world), float(o.quality),
                     self._radius(o) if j is not None else None,
                     None if o.stereo_rho is None else float(o.stereo_rho), why.get(k)))
            rows = []
            for f in self.fruits.values():
                radius = f.radius if f.radius_n else self.config.default_radius_m
                if f.cov_text is None:
                    f.cov_text = cov_to_json(f.covariance)
                rows.append((f.id, *(float(x) for x in f.position), f.cov_text, f.status, f.first_seen,
                             f.last_seen, len(f.views), f.epoch, f.landmark, radius, f.n_missed, f.picked_at))
            db.executemany(
                    "INSERT INTO fruits(id, x, y, z, cov, status, first_seen, last_seen, n_views, epoch, landmark, "
                    "radius, n_missed, picked_at) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?) ON CONFLICT(id) DO UPDATE SET "
                    "x=excluded.x, y=excluded.y, z=excluded.z, cov=excluded.cov, "
                    "status=CASE WHEN fruits.status='picked' THEN 'picked' ELSE excluded.status END, "
                    "last_seen=excluded.last_seen, n_views=excluded.n_views, epoch=excluded.epoch, "
                    "landmark=excluded.landmark, radius=excluded.radius, n_missed=excluded.n_missed", rows)
            db.executemany("UPDATE views SET fused_pose=? WHERE idx=?",
                           [(pose_to_json(self.graph.pose(i)), i) for i in list(self._view_index) + [idx]])
            self.store.set_meta("next_fruit", self._next_fruit)
            self.store.set_meta("next_landmark", self._next_landmark)
            self.store.set_meta("next_view", idx + 1)
            self.store.set_meta("landmark_prior_sigma", self._landmark_prior or 0.0)
            if on_before_commit is not None:
                on_before_commit()
        self._next_view = idx + 1

    # -- batch ----------------------------------------------------------------------------
    def optimize_batch(self) -> None:
        """Levenberg–Marquardt over the whole graph; writes positions, covariances and fused poses.

        For offline runs: association still used the incremental estimates.  A later
        :meth:`ingest` continues from ISAM2's estimate again.
        """
        if not self.fruits and not self._view_index:
            return
        self.graph.batch_optimize()
        db = self.store.db
        with self.store.transaction():
            for f in self.fruits.values():
                if self.graph.has_point(f.landmark):
                    f.position = self.graph.point(f.landmark)
                    f.covariance = self.graph.point_covariance(f.landmark)
                    f.cov_text = None
                    db.execute("UPDATE fruits SET x=?, y=?, z=?, cov=? WHERE id=?",
                               (*(float(x) for x in f.position), cov_to_json(f.covariance), f.id))
            for i in self._view_index:
                db.execute("UPDATE views SET fused_pose=? WHERE idx=?", (pose_to_json(self.graph.pose(i)), i))
