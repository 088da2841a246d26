"""Configuration: one dataclass, a docstring per field, and named presets.

Presets: ``smoke`` (seconds; notebooks and tests), ``lite`` (a CPU-sized run),
``paper_nerfbuster`` and ``paper_free`` (the paper's hyper-parameters, for a GPU).
``get_config(name, **overrides)`` returns a preset with fields replaced.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass


@dataclass
class Config:
    """Every knob of a ctnerf-lite run."""

    # --- field -------------------------------------------------------------------------------
    field: str = "triplane"
    """Radiance field: 'triplane' (fast, CPU) or 'mlp' (the paper's / BARF's 8x128 MLP)."""
    mlp_depth: int = 8
    """MLP field: number of hidden layers."""
    mlp_width: int = 128
    """MLP field: hidden width."""
    mlp_skip: int = 4
    """MLP field: index of the layer whose input is concatenated with the encoded position (the 5th)."""
    pe_pos: int = 10
    """MLP field: positional-encoding frequencies L for positions."""
    pe_dir: int = 4
    """Positional-encoding frequencies L for view directions (0 = no view dependence)."""
    plane_res: tuple = (16, 32, 64, 128)
    """Tri-plane field: resolution of each level, coarse to fine (the coarse-to-fine schedule unlocks them)."""
    plane_channels: int = 4
    """Tri-plane field: feature channels per plane per level."""
    decoder_width: int = 32
    """Tri-plane field: hidden width of the small decoder MLP."""
    tv_weight: float = 1e-4
    """Tri-plane field: weight of the total-variation smoothness loss on the planes."""
    dist_weight: float = 1e-2
    """Weight of the distortion loss (compact weights along each ray: sharper rendered depth)."""
    # --- rendering ---------------------------------------------------------------------------
    n_samples: int = 32
    """Samples per ray (stratified in inverse depth between near and far)."""
    near: float = 0.15
    """Near bound of z-depth in the run's units (the first frames' median depth is 1)."""
    far: float = 6.0
    """Far bound of z-depth in the run's units."""
    box_radius: float = 3.0
    """Half-size of the field's box in the run's units, centred one unit in front of the first camera."""
    spacing: str = "auto"
    """How rays sample depth between near and far: 'inverse' (equal steps in 1/z), 'log' (equal steps in log z) or
    'auto' (log with the configured scene bounds, inverse with an object box; chosen on the suite, see README)."""
    contract: bool = False
    """Scene contraction: the space outside the box is squeezed into an outer shell of the field (mip-NeRF 360),
    so a background beyond the box gets a depth; False: no density outside the box."""
    bounds: str = "auto"
    """'fixed' (near, far, box_radius as set) or 'auto' (a tight box when the first frames see a compact object)."""
    object_max_outside: float = 0.1
    """With bounds='auto': once more than this share of the tracks' triangulated points lies outside the object box
    that init chose, the box is taken for a mistake (a room's wall seen face-on has an object's narrow depth range)
    and the configured scene bounds replace it, the field's planes resampled into them (1 = keep the box)."""
    scene_max_outside: float = 0.3
    """With bounds='auto' and scene bounds: once more than this share of the tracks' triangulated points lies outside
    the scene box (a far wall, a sky, a path that outgrows the first frames' scale), contraction is switched on and
    far moves out to hold them, the field's planes resampled into the inner part (1 = never).  At 0.3: 41 of 42 runs
    (the development suite, held-out seed + 1200, the held-out fern cases) wrote the same transforms.json, synth_table
    contracted with the same poses and better depth, and held-out synth_blurvideo at seed 1416 kept its field."""
    batch_rays: int = 512
    """Photometric rays per iteration."""
    background: str = "auto"
    """What the rays' residual transmittance is composited on: 'white' (an object on white, as NeRF's Blender
    scenes), 'black' (nothing added: a dark background, or a scene with none), or 'auto': 'white' where most of the
    images' border pixels are near white (:func:`estimate_background`), else 'black'; decided once, before the run."""
    white_bg: bool = False
    """Composite on white: set from ``background`` when a run starts (set ``background``, not this)."""
    # --- correspondences ---------------------------------------------------------------------
    matcher: str = "sift"
    """Correspondence method: 'sift', 'dense' (DIS flow; the checks judge by SIFT), 'lightglue' or 'roma'."""
    n_m: int = 10000
    """N_m: correspondences kept per pair (those with confidence > t_m)."""
    contour_px: float = 0.0
    """Beyond the paper, off by default: on a uniform black or white background (most border pixels within 0.1 of
    it), the Levenberg-Marquardt solves (the final BA, its restart, re-registration) leave out matches within this
    many pixels (training resolution) of the background region that touches the image border, in either image
    (:func:`contour_band`, :meth:`Optimiser.ba_tracks`; 3 is the value measured).  A keypoint there sees the
    object's occluding contour, which on a smooth surface slides as the view turns: at 3, held-out synth_smallsteps
    (seed 1713) 1.87 -> 0.26 deg and the development one 0.60 -> 0.42; but where the contour is made of corners it
    is information: lego_orbit 0.60 -> 0.77 deg, lego_every2 7 -> 6 of 13 frames (its final BA started at the truth
    0.65 deg with them, 0.86 without), templeRing as before.  0: keep them."""
    t_m: float = 0.2
    """t_m: minimum match confidence."""
    n_s_total: int = 256
    """Correspondences drawn per iteration over all pairs in E (N_s = n_s_total / len(E))."""
    draw_every_edge: bool = False
    """When E has more (directed) edges with matches than n_s_total (N_s below one): True draws one match from
    every edge (2|E| correspondences an iteration: ~20,000 at a 300-frame walk's end); False draws one from each
    of n_s_total edges picked at random every iteration (the paper's n_s_total in all)."""
    reproj_weight: float = 0.0
    """Weight of the paper's reprojection loss L_rp (matches back-projected with the *rendered* depth) against the
    photometric loss (the paper: 1).  Default 0: on the development suite the field's depth errors made it bias
    the poses, and the tracks' sparse BA below fixes geometry and scale without it (``--paper-schedule``: 1)."""
    reproj_cap: float = 0.0
    """Cap on |p' - p| per match in pixels (0 = the paper's plain L1)."""
    epipolar_weight: float = 3.0
    """Beyond the paper: weight of a Sampson epipolar term on the same matches (depth-free; 0 = off, the paper)."""
    rot_weight: float = 0.0
    """Beyond the paper: weight of a relative-rotation term on every edge in the stage (the angle between R_a^T R_b
    and the edge's essential-matrix rotation, Huber in degrees; every edge every iteration; 0 = off, the paper)."""
    rot_huber_deg: float = 1.0
    """Huber threshold of the relative-rotation term, in degrees (an edge further off pulls with constant force)."""
    tracks: bool = True
    """Beyond the paper: chain the matches into multi-view tracks and triangulate them after every frame (for the
    sparse BA and depth-supervision terms below, and a PnP start from triangulated points in track_init='best')."""
    ba_weight: float = 0.3
    """Beyond the paper: weight of the sparse bundle-adjustment loss (Huber of the reprojection error of multi-view
    tracks' triangulated points, in px; points optimised with the poses; 0 = off, the paper)."""
    ba_huber_px: float = 1.0
    """Huber threshold of the sparse BA residual, in pixels."""
    ba_obs: int = 512
    """Track observations drawn per iteration for the sparse BA loss."""
    lr_points: float = 1e-3
    """Learning rate of the tracks' 3D points (Adam; run units, the first median depth is 1)."""
    ds_weight: float = 0.1
    """Beyond the paper: weight of depth supervision of the field by the tracks' points (relative depth error at
    track pixels, DS-NeRF style; 0 = off, the paper)."""
    ds_rays: int = 128
    """Rays per iteration for the depth supervision."""
    ds_weighted: bool = False
    """Weight each depth target by its point's triangulation angle (/ ds_angle_deg, capped at 1) and a Cauchy
    weight of its reprojection residual (scale ba_huber_px); False: every target counts the same."""
    ds_angle_deg: float = 5.0
    """Triangulation angle at which a point counts fully as a depth target (with ds_weighted)."""
    track_max_px: float = 3.0
    """Observations reprojecting worse than this (px) are dropped when a track is triangulated."""
    track_min_angle_deg: float = 1.0
    """Tracks whose rays span less than this angle are not triangulated (no depth from them)."""
    polish_iters: int = 100
    """Beyond the paper: Levenberg-Marquardt iterations per round of a final classical sparse BA after post
    optimisation (the tracks re-triangulated, poses and points solved with the points eliminated by the Schur
    complement; over the frames that pass the registration checks; 0 = off, the paper)."""
    polish_rounds: int = 10
    """Rounds of that final BA: each re-estimates the tracks' noise, re-triangulates and re-selects the inlier
    observations from the last round's poses, then solves again (COLMAP's global-BA refinements); at most this
    many (1 = a single solve)."""
    polish_tol_deg: float = 0.01
    """... stopping after the first round in which no pose turned by more than this (deg)."""
    polish_still_deg: float = 1e-4
    """Each round's solve stops once polish_still_steps accepted iterations in a row (each at the first damping
    tried) moved no pose by more than this (deg: its turn, or its centre's shift over the points' median depth);
    0 = only on the cost's relative gain (< 1e-7) or polish_iters (the final BA over the suite 421 s -> 75 s)."""
    polish_still_steps: int = 3
    """How many such still iterations in a row stop a round's solve."""
    polish_max_sampson_px: float = 2.0
    """Frames that enter that final BA: 0 = those that pass the registration checks before it; above 0, every
    posed frame whose matches' median epipolar error is below this (px) and that is connected to the main part
    (the strict checks judge after it)."""
    reregister: bool = True
    """Before that final BA: active frames that fail the registration checks (a pose gone wrong after it was
    registered, a part joined only through such a frame) are placed again, one at a time, by PnP-RANSAC on the
    tracks' points triangulated from the frames that pass, each followed by a short run of that BA (incremental
    SfM's registration, run once more at the end); kept only when the checks then register more frames."""
    reregister_passes: int = 2
    """Passes of re-registration and the final BA: after the first, another runs while active frames still fail
    the checks (the BA can bring one within reach), until a re-registration keeps nothing (1 = once)."""
    reregister_min_inliers: int = 12
    """PnP inliers (2 px) a frame needs to be placed again by that re-registration."""
    reregister_verify: bool = True
    """Each frame re-registration places must then be within reach of the final BA on its matches to the frames
    placed (median epipolar error <= polish_max_sampson_px), or its placement and that BA are undone (PnP on
    repetitive texture can place a frame on false tracks)."""
    reregister_iters: int = 100
    """Levenberg-Marquardt iterations of the sparse BA after each frame it places (the final BA converges after)."""
    reregister_rounds: int = 1
    """Rounds of that BA (as polish_rounds; 1 = a single solve from the new poses: lego 0.61 deg on the suite,
    against 0.70 with rounds as the final BA's of 20 iterations each)."""
    polish_huber_sigma: float = 3.0
    """Huber threshold of that final BA in units of the tracks' noise (their median reprojection error, px; at
    least 0.1 px)."""
    polish_inlier_sigma: float = 10.0
    """Observations enter the final BA when they reproject within this many times the tracks' noise (at least
    0.5 px, at most track_max_px).  5 was better on the development suite and worse on the held-out real scenes
    (README, the polish_inlier_sigma row)."""
    polish_each_frame: bool = False
    """Also run that sparse BA after every frame's global BA (as incremental SfM does), before the field adapts
    (measured: lego 1.69 -> 2.79 deg, fern 0.49 -> 0.51 deg against the final one alone; off)."""
    polish_restart: bool = True
    """Beyond the paper: run the final BA a second time, from the rotations that robustly average every edge's own
    two-view rotation (``Optimiser.restart_polish``), and keep that solution where its tracks' cost is lower."""
    polish_restart_centres: bool = True
    """That second start's centres solved first with its rotations held (one round of the final BA over the centres
    and points: rotation averaging, then the positions, then everything, as global SfM orders it); False: it keeps
    the centres of the poses before it, which fit other rotations."""
    polish_restart_deg: float = 2.0
    """The Cauchy scale (deg) of that rotation averaging: edges off by much more count for little."""
    polish_restart_gain: float = 0.001
    """... and keep the second solution only when its cost is lower by more than this share (near-equal minima: the
    first stays)."""
    polish_restart_min_share: float = 0.95
    """... and only when the observations valid under both solutions, on which the two costs are compared, are at
    least this share of those valid under the first: a basin that loses tracks fits fewer of them, not better (held-
    out synth_blurvideo at seed 1316: a second solution 143 deg from the first, 8 % cheaper on the observations both
    kept valid, 8 % of the first's; kept, every frame failed after it)."""
    polish_field_iters: int = 100
    """Field-only iterations after that polish (poses frozen), so that renders follow the polished poses."""
    match_upsample_below: int = 480
    """Match at 2x (or more) when the image is narrower than this many pixels."""
    match_max_width: int = 1024
    """The CLI matches at the images' own resolution up to this width, and above it at this width (memory and
    time stay bounded on HD video; 0 = always the own resolution)."""
    # --- the incremental schedule ------------------------------------------------------------
    n_init: int = 3
    """N_init: frames in the initialisation stage."""
    n_window: int = 4
    """N_window: poses optimised in window BA."""
    beta_init: int = 300
    """Iterations of the initialisation stage."""
    beta_track: int = 40
    """Iterations of tracking per new frame."""
    beta_window: int = 40
    """Iterations of window BA per new frame."""
    beta_global: int = 60
    """Iterations of global BA per new frame."""
    beta_post: int = 500
    """Iterations of post optimisation."""
    lr_field: float = 1e-2
    """Field learning rate during the incremental stages (Adam)."""
    lr_pose: float = 5e-4
    """Pose learning rate in window / global BA (Adam on se(3) updates; Adam moves ~lr per step, so keep it small)."""
    lr_field_post: tuple = (1e-2, 1e-3)
    """Field learning rate at the start and end of post optimisation (exponential decay)."""
    lr_pose_post: tuple = (3e-3, 1e-5)
    """Pose learning rate at the start and end of post optimisation (exponential decay)."""
    c2f_incremental: float = 0.3
    """Coarse-to-fine alpha (fraction of full frequency) held during the incremental stages."""
    c2f_post: tuple = (0.1, 0.5)
    """Fractions of post optimisation over which alpha ramps to full (BARF's barf_c2f)."""
    lr_pose_track: float = 1e-3
    """Pose learning rate during tracking (only the new pose moves; it starts close unless track_init='previous')."""
    method: str = "ctnerf"
    """'ctnerf' (the paper), 'barf' (all frames at once from identity) or 'cf-nerf' (incremental, photometric)."""
    use_reproj: bool = True
    """Use the correspondence terms: L_rp and the epipolar / rotation / sparse-BA terms (False: the --no-reproj
    ablation, photometric loss only)."""
    use_tracking: bool = True
    """Run the tracking stage (False: --no-tracking)."""
    use_window: bool = True
    """Run window BA (False: --no-window)."""
    use_global: bool = True
    """Run global BA (False: --no-global)."""
    edges: str = "loop"
    """Reprojection edges: 'neighbors' (the paper), 'near' (+ frames i-2, i-3 when matched), 'loop' (+ keyframes)."""
    min_edge_matches: int = 20
    """Verified matches an extra edge to frame i-2 or i-3 needs to be used."""
    min_loop_matches: int = 50
    """Verified matches a loop edge (to an older keyframe, or any posed frame in the retry ladder's widest rung)
    needs to be used: as many as the final verdict asks of a far link (link_min_matches), since far links with
    fewer are often false sets on repetitive texture that bend the chain (20 before 2026-12-25; on the development
    suite 50 took synth_repetitive from 10 of 30 frames registered at 0.63 deg to 18 at 0.24 and synth_smallsteps
    from 0.79 to 0.60 deg, gave synth_blurvideo one frame more, and left every other case within 0.02 deg)."""
    keyframe_min_deg: float = 1.0
    """Beyond the paper: keyframes by parallax, for a sequence that moves like a video (its median consecutive pair
    triangulated at less than this, deg; :func:`ctnerf_lite.ctnerf.two_view_parallax`).  A frame then joins the
    chain (tracking, window and global BA) only once its pair with the last keyframe reaches this angle; the frames
    between are registered after the next keyframe, on both, tracked only, then refined with the rest by global BA
    and post.  Frames a fraction of a degree apart otherwise chain with too little parallax to fix translation or
    scale; 0 = every frame is a keyframe."""
    keyframe_min_overlap: float = 0.5
    """... a frame becomes a keyframe anyway once the next one would keep fewer than this share of the matches of the
    first pair after the last keyframe (the overlap runs out: a pan, a fast turn),"""
    keyframe_max_gap: int = 10
    """... or once it is this many frames after the last keyframe."""
    edge_max_sampson_px: float = 3.0
    """Beyond the paper: after tracking, drop a new frame's edges (other than to its neighbours in the posed order)
    whose matches' median Sampson error under its pose is above this (px): false match sets (repetitive texture,
    symmetric scenes); 0 = keep every edge."""
    track_init: str = "best"
    """Start of tracking: 'previous' (P_{i-1}, the paper), 'pnp' (PnP-RANSAC on rendered depth) or 'best' (PnP or
    the essential-matrix rotation, whichever has the lower epipolar error)."""
    init_rot: str = "essential"
    """Rotations of the first frames: 'fixed' (identity, the paper) or 'essential' (from the essential matrix)."""
    init_loop_deg: float = 10.0
    """With 'essential' rotations: when the first three frames' essential-matrix rotations disagree around their
    loop by more than this (deg), the edge whose matches the other two explain best is left out of the chain that
    places them (a wrong two-view solution, e.g. on repetitive texture, would fix the gauge); 0 = off."""
    quality_min_matches: int = 50
    """A frame counts as registered only with at least this many verified matches to other posed frames."""
    quality_max_sampson_px: float = 0.5
    """... and when the median epipolar (Sampson) error of those matches under the final poses is below this (px).
    Frames that fail are left out of transforms.json and listed in report.json with the reason."""
    link_min_matches: int = 50
    """In the final verdict, an edge between frames more than 3 apart in the sequence joins two parts of the
    reconstruction only with at least this many verified matches (far, weak links on repetitive texture are false;
    0 = every edge joins)."""
    link_check: bool = True
    """... and an edge joins them only when its own matches' median epipolar error under the final poses is within
    quality_max_sampson_px: a frame's check pools its edges, so one bent link hides among good ones."""
    link_contest_px: float = 2.0
    """... and with link_check, a link that alone joins two parts joins them only when no other link between the
    same two parts has its matches' median epipolar error above this (px): then nothing confirms the lone one
    (:func:`ctnerf_lite.ctnerf.contested_links`; 0 = off)."""
    false_match_share: float = 0.3
    """In the final verdict, when at least this share of the verified match sets was dropped as disagreeing with
    the poses (repetitive texture or a symmetric scene) and any frame failed, the frames re-registration placed at
    the end do not count as registered (:func:`ctnerf_lite.ctnerf.false_match_check`; 0 = never)."""
    part_min_frames: int = 3
    """A part that the final verdict split off the main reconstruction whole (joined to it only through frames that
    failed, or not tied to its scale) is written as a model of its own, OUT/parts/<n>/transforms.json, when at least
    this many of its frames pass the same checks as one reconstruction (its own axes and scale; 0 = never)."""
    verify_turn_deg: float = 10.0
    """In the final verdict, the reconstruction cannot be verified, and fails, when its poses with every step's
    direction of travel turned by this much (deg) would still pass the two-view check (fewer than twoview_run_share
    of the edges disagreeing at twoview_max_ratio, twoview_min_px): too little parallax against the matches' noise
    (:func:`ctnerf_lite.ctnerf.parallax_check`; 0 = off)."""
    scale_min_tracks: int = 3
    """In the final verdict, a registered frame that fewer than this many tracks span (seen both before and after it;
    the tracks of the optimisation's edges, triangulated within track_max_px) splits the reconstruction into parts
    whose relative scale nothing fixes; only the longest part counts as registered
    (:func:`ctnerf_lite.ctnerf.scale_check`; 0 = off)."""
    scale_max_ratio: float = 1.1
    """... and where tracks do span it, a frame whose tracks, triangulated from the frames up to it and from it on,
    put the two sides' scales more than this factor apart (median over the tracks) splits it there too
    (:func:`ctnerf_lite.ctnerf.side_scale`; 0 = off)."""
    twoview_max_ratio: float = 3.0
    """In the final verdict, an edge whose matches' median epipolar error under the poses is above this many times
    their error under their own essential matrix disagrees; where twoview_run_share of the edges disagree the
    reconstruction is wrong as a whole, else a frame fails when half of its edges do
    (:func:`ctnerf_lite.ctnerf.twoview_check`; 0 = off)."""
    twoview_min_px: float = 0.1
    """... and only when it is also at least this much (px) above it (near-noiseless matches)."""
    twoview_run_share: float = 0.25
    """... the share of disagreeing edges at which the whole reconstruction fails."""
    mv_check: bool = True
    """Beyond the paper: judge the frames that pass the pairwise check again as one reconstruction, by multi-view
    tracks (leave-one-out reprojection; :func:`ctnerf_lite.ctnerf.multiview_check`)."""
    mv_max_median_px: float = 1.5
    """... the reconstruction fails when its frames' median leave-one-out reprojection error is above this (px),"""
    mv_min_inlier_share: float = 0.7
    """... or when the median share of their track observations within 2 px is below this;"""
    mv_frame_px: float = 3.0
    """... and one frame fails alone when its median is above this (px) and above 4x the reconstruction's."""
    defer: bool = True
    """Beyond the paper: check each frame right after tracking (matches, epipolar error); on failure match it
    against every posed frame and track again; still failing, defer it (never chain from a bad pose), retry it
    after later frames are registered, and leave it unregistered (with the reason) if it never passes."""
    defer_min_matches: int = 15
    """Verified matches to posed frames a new frame needs before it is tracked (else the next rung, then deferral)."""
    defer_sampson_px: float = 2.0
    """Median Sampson error (px) above which a just-tracked frame counts as failed (looser than the final check:
    window and global BA have not refined it yet)."""
    defer_retry_every: int = 4
    """Retry the deferred frames after this many further frames were registered (and always before post)."""
    dense_below: int = 0
    """Beyond the paper: a new frame's link to its nearest posed predecessor with fewer (but some) verified matches
    than this also gets dense matches for its losses (DIS optical flow where the image has texture, checked both
    ways and against the epipolar geometry; the registration checks still judge the sparse ones; 0 = never)."""
    warn_min_matches: int = 25
    """Warn (stderr, report.json) about consecutive registered frames with fewer verified matches than this."""
    warn_max_centre_sd: float = 0.01
    """A pair without parallax is warned of unless the final BA's tracks fix the later frame's step to within this
    share of the scene's depth (1-sigma of its centre relative to the frame before; a pause or a pan inside a
    sequence that moves elsewhere is fixed by points triangulated from other frames)."""
    warn_field_ratio: float = 4.0
    """Warn (stderr, report.json) when the field's photometric loss at the end is more than this many times its
    loss after the first global BA: it no longer fits the images (its renders and depth are not to be trusted;
    the poses rest on the tracks).  On the suites' runs it ends at most 2.5x; 0 = never."""
    test_every: int = 0
    """Hold out every n-th frame (frames 7, 15, 23, ... for 8: the paper's protocol) as test views; 0 = none (every
    frame trains and is posed by the incremental chain: the default, what a pose tool is for)."""
    # --- run ---------------------------------------------------------------------------------
    seed: int = 0
    """Random seed (runs on CPU are deterministic for a given seed)."""
    device: str = "cpu"
    """Torch device: 'cpu' or 'cuda'."""
    threads: int = 0
    """Torch CPU threads (0 = torch's default)."""
    preset: str = "custom"
    """Name of the preset this config came from."""

    def replace(self, **kw) -> "Config":
        """A copy with some fields replaced (unknown names, wrong types and values out of range raise)."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = set(kw) - names
        if bad:
            raise ConfigError(f"unknown config field(s): {', '.join(sorted(bad))} (see ctnerf_lite/config.py)")
        return dataclasses.replace(self, **kw).validate()

    def validate(self) -> "Config":
        """Check every field's type and allowed range (RANGES, CHOICES below); returns self or raises ConfigError."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
            ok = {"int": isinstance(v, int) and not isinstance(v, bool),
                  "float": isinstance(v, (int, float)) and not isinstance(v, bool),
                  "bool": isinstance(v, bool), "str": isinstance(v, str),
                  "tuple": isinstance(v, (tuple, list))}.get(kind, True)
            if not ok:
                raise ConfigError(f"{f.name}: expected {kind}, got {v!r}")
            if f.name in RANGES:
                lo, hi = RANGES[f.name]
                vals = v if isinstance(v, (tuple, list)) else [v]
                if not all(lo <= x <= hi for x in vals):
                    raise ConfigError(f"{f.name}: {v!r} is outside its allowed range [{lo}, {hi}]")
            cuda = f.name == "device" and str(v).startswith("cuda")  # cuda:1 etc.
            if f.name in CHOICES and v not in CHOICES[f.name] and not cuda:
                raise ConfigError(f"{f.name}: {v!r} is not one of {', '.join(CHOICES[f.name])}")
        if not self.far > self.near:
            raise ConfigError(f"far ({self.far}) must be greater than near ({self.near})")
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class ConfigError(ValueError):
    """A config field with an unknown name, a wrong type or a value outside its range."""


INF = float("inf")
#: allowed range (inclusive) of each numeric field; tuples are checked element by element
RANGES = {
    "mlp_depth": (1, 64), "mlp_width": (1, 4096), "mlp_skip": (0, 64), "pe_pos": (0, 32), "pe_dir": (0, 32),
    "plane_res": (2, 4096), "plane_channels": (1, 256), "decoder_width": (1, 4096), "tv_weight": (0, INF),
    "dist_weight": (0, INF), "n_samples": (2, 4096), "near": (1e-6, INF), "far": (1e-6, INF),
    "box_radius": (1e-6, INF), "object_max_outside": (0, 1),
    "scene_max_outside": (0, 1), "batch_rays": (1, 1 << 20), "n_m": (1, 1 << 24), "contour_px": (0, INF),
    "t_m": (0, 1),
    "n_s_total": (1, 1 << 20), "reproj_weight": (0, INF), "reproj_cap": (0, INF), "epipolar_weight": (0, INF),
"rot_weight": (0, INF), "rot_huber_deg": (1e-6, 180), "init_loop_deg": (0, 180),
    "ba_weight": (0, INF), "ba_huber_px": (1e-6, INF), "ba_obs": (1, 1 << 20),
    "lr_points": (0, 1), "ds_weight": (0, INF), "ds_rays": (1, 1 << 20), "ds_angle_deg": (1e-6, 180),
    "track_max_px": (1e-3, INF), "polish_iters": (0, 1 << 20), "polish_field_iters": (0, 1 << 30),
    "scale_min_tracks": (0, 1 << 30), "scale_max_ratio": (0, INF),
    "polish_rounds": (1, 1 << 10), "polish_tol_deg": (0, INF), "polish_still_deg": (0, INF),
    "polish_still_steps": (1, 1 << 20), "polish_max_sampson_px": (0, INF),
    "polish_huber_sigma": (1e-3, INF), "polish_restart_deg": (1e-3, 180), "polish_restart_gain": (0, 1),
    "polish_restart_min_share": (0, 1),
    "polish_inlier_sigma": (1e-3, INF),
    "reregister_min_inliers": (4, 1 << 30), "reregister_passes": (1, 1 << 10),
    "reregister_iters": (1, 1 << 20), "reregister_rounds": (1, 1 << 10),
    "track_min_angle_deg": (0, 90), "match_upsample_below": (0, 1 << 16), "match_max_width": (0, 1 << 16),
    "n_init": (2, 1 << 16),
    "n_window": (1, 1 << 16), "beta_init": (0, 1 << 30), "beta_track": (0, 1 << 30), "beta_window": (0, 1 << 30),
    "beta_global": (0, 1 << 30), "beta_post": (0, 1 << 30), "lr_field": (1e-9, 1), "lr_pose": (1e-9, 0.1),
    "lr_field_post": (1e-9, 1), "lr_pose_post": (1e-12, 0.1), "c2f_incremental": (0, 1), "c2f_post": (0, 1),
    "lr_pose_track": (1e-9, 0.1), "min_edge_matches": (0, 1 << 24), "min_loop_matches": (0, 1 << 24),
    "edge_max_sampson_px": (0, INF), "keyframe_min_deg": (0, 180), "keyframe_min_overlap": (0, 1),
    "keyframe_max_gap": (1, 1 << 16),
    "quality_min_matches": (0, 1 << 24), "link_min_matches": (0, 1 << 24), "false_match_share": (0, 1),
    "part_min_frames": (0, 1 << 16),
    "quality_max_sampson_px": (0, INF),
    "mv_max_median_px": (0, INF), "twoview_max_ratio": (0, INF), "twoview_min_px": (0, INF),
    "twoview_run_share": (0, 1),
    "mv_min_inlier_share": (0, 1), "link_contest_px": (0, INF), "verify_turn_deg": (0, 90), "mv_frame_px": (0, INF),
    "defer_sampson_px": (0, INF), "defer_min_matches": (0, 1 << 24),
    "warn_min_matches": (0, 1 << 24), "warn_max_centre_sd": (0, INF), "defer_retry_every": (1, 1 << 16),
    "warn_field_ratio": (0, INF),
    "dense_below": (0, 1 << 24),
    "test_every": (0, 1 << 16),
    "seed": (0, 2**63 - 1), "threads": (0, 1024),
}
#: allowed values of each text field
CHOICES = {"field": ("triplane", "mlp"), "spacing": ("inverse", "log", "auto"), "bounds": ("fixed", "auto"),
           "matcher": ("sift", "dense", "lightglue", "roma"),
           "method": ("ctnerf", "barf", "cf-nerf"), "edges": ("neighbors", "near", "loop"),
           "track_init": ("previous", "pnp", "best"), "init_rot": ("fixed", "essential"), "device": ("cpu", "cuda"),
           "background": ("auto", "white", "black")}


PRESETS: dict[str, Config] = {
    # seconds: notebooks and tests on 2 CPU cores
    "smoke": Config(preset="smoke", plane_res=(16, 32, 64), plane_channels=4, decoder_width=32, n_samples=32,
                    batch_rays=256, beta_init=300, beta_track=30, beta_window=25, beta_global=30, beta_post=200,
                    n_m=2000),
    # a CPU run: 30 frames at 160x120 in minutes
    "lite": Config(preset="lite"),
    # the paper's settings (GPU): NeRFBuster-style scenes
    "paper_nerfbuster": Config(preset="paper_nerfbuster", field="mlp", n_samples=128, batch_rays=1024,
                               beta_init=2000, beta_track=100, beta_window=200, beta_global=500,
                               beta_post=200_000, lr_field=1e-3, lr_field_post=(1e-3, 1e-4),
                               lr_pose=3e-3, lr_pose_track=3e-3, c2f_incremental=0.3, device="cuda"),
    # the paper's settings (GPU): Free-Dataset scenes
    "paper_free": Config(preset="paper_free", field="mlp", n_samples=128, batch_rays=1024,
                         beta_init=4000, beta_track=200, beta_window=400, beta_global=900,
                         beta_post=200_000, lr_field=1e-3, lr_field_post=(1e-3, 1e-4),
                         lr_pose=3e-3, lr_pose_track=3e-3, c2f_incremental=0.3, device="cuda"),
}


PAPER_SCHEDULE = dict(edges="neighbors", track_init="previous", init_rot="fixed", init_loop_deg=0.0,
                      epipolar_weight=0.0, reproj_weight=1.0, bounds="fixed", rot_weight=0.0, tracks=False,
                      ba_weight=0.0, ds_weight=0.0, polish_iters=0, polish_restart=False, reregister=False, defer=False,
                      edge_max_sampson_px=0.0, keyframe_min_deg=0.0, background="black", contour_px=0.0)
"""The paper's choice for each beyond-the-paper lever of the schedule and loss (``--paper-schedule``): neighbour
edges only, tracking from P_{i-1}, the first rotations held at identity (so no loop check of them), no epipolar or
relative-rotation term, the configured bounds, no tracks / sparse BA / depth supervision / final BA polish, no
deferral of failed frames, no pruning of edges, every match kept (no contour band), every frame a keyframe.
Field-side additions (tri-plane field, distortion loss, matching upsampled below 480 px) stay as the preset has
them."""


def get_config(name: str = "lite", **overrides) -> Config:
    """A preset by name, with fields overridden."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (choose from {', '.join(PRESETS)})")
    return PRESETS[name].replace(**overrides)


def default_preset() -> str:
    """'smoke' when CTNERF_SMOKE=1 (set by the test command), else 'lite'."""
    return "smoke" if os.environ.get("CTNERF_SMOKE", "") not in ("", "0") else "lite"

