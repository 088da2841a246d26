"""Part 4: the incremental schedule, checkpoints and resume, bad input, the CLI contract."""
import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import made_once

from ctnerf_lite.config import get_config
from ctnerf_lite.ctnerf import (
    Optimiser,
    SceneBox,
    centre_given_rotation,
    compose_update,
    essential_init,
    init_loop,
    make_optimiser,
    object_bounds,
    pnp_init,
    pose_errors,
    rotation_error_deg,
    run,
    split_frames,
    translation_given_rotation,
)
from ctnerf_lite.matchers import match
from data_tools import load_scene
from data_tools.synth import make_scene, write_synthetic


@pytest.fixture(scope="module")
def orbit96(tmp_path_factory):
    """The default 30-frame orbit (~12 deg steps) at 96x72 (rendered once per test session)."""
    return made_once(tmp_path_factory, "orbit96", lambda: make_scene("orbit", 30, (96, 72)))


def _matcher(images, cfg):
    return lambda i, j: match(images[i], images[j], cfg.matcher, upsample_below=cfg.match_upsample_below)


TINY = dict(beta_init=40, beta_track=6, beta_window=6, beta_global=6, beta_post=20, batch_rays=128, n_samples=16)


def test_split_frames():
    train, test = split_frames(17, 8)
    assert test == [7, 15] and 0 in train and len(train) == 15
    assert split_frames(5, 0) == ([0, 1, 2, 3, 4], [])


def test_smoke_recovers_12_frames(orbit96):
    imgs, _, K, c2w = orbit96
    cfg = get_config("smoke", test_every=8)  # the paper's protocol: frame 7 held out
    res = run(imgs[:12], K, cfg, _matcher(imgs, cfg), progress=False)
    assert res.c2w.shape == (12, 4, 4) and np.isfinite(res.c2w).all()
    err = pose_errors(res.c2w, c2w[:12])
    # measured 0.57 deg / 0.21 % (frame 7: 0.52 deg) before the final BA; allowed 3x
    assert err["rot_mean"] <= 1.7 and err["trans_rel"] <= 0.006, (err["rot_mean"], err["trans_rel"])
    assert 7 in res.test  # the held-out frame got a pose too
    assert err["rot_deg"][7] <= 1.6
    stages = [e["stage"] for e in res.log]
    assert stages[:2] == ["keyframes", "init"], stages[:3]  # the choice first: its 12° steps all keyframes
    assert res.keyframes is None and res.log[0]["keyframes"] == res.train
    assert {"track", "window", "global", "post", "polish", "refit", "track_test"} <= set(stages)
    assert stages.index("post") < stages.index("polish") < stages.index("polish_restart_centres") \
        == stages.index("polish_restart") - 1 == stages.index("refit") - 2
    assert res.log[-1]["frame"] == 7 and res.log[-1]["stage"] in ("track_test", "test_time")
    polish = res.log[stages.index("polish")]
    assert polish["frames"] == 11 and polish["cost"][1] < polish["cost"][0] and polish["moved_deg_max"] > 0
    turns = polish["round_turn_deg"]  # rounds until none turns a pose by more than polish_tol_deg
    assert len(turns) == polish["rounds"] <= cfg.polish_rounds
    assert turns[-1] <= cfg.polish_tol_deg < min(turns[:-1], default=1.0) or polish["rounds"] == cfg.polish_rounds


@pytest.fixture(scope="module")
def fitted10(orbit96):
    """The first 10 frames of the orbit fitted in smoke mode without the final BA (and so without re-registration):
    an optimiser to fork for experiments on the end of the schedule."""
    imgs, _, K, _ = orbit96
    cfg = get_config("smoke", test_every=0, polish_iters=0)
    images = imgs[:10]
    base = make_optimiser(images, K, cfg, _matcher(images, cfg))
    base.fit()
    return base


def test_depth_diagnostic_of_the_points(orbit96, fitted10):
    """The log's depth diagnostic judges the tracks' points apart from the field: points placed at the exact depth of
    a frame's track pixels give depth_err_points 0 there, at any scale of the run (the error is relative, after a
    median scale), and depths spread evenly from 10 % short to 10 % long give 5 %; the rendered-depth figure stays
    beside it."""
    from ctnerf_lite.ctnerf import backproject

    _, depths, _, _ = orbit96
    o = fitted10.fork()
    o.gt_depth = depths[:10]
    k = o.active[-1]
    T, P = o.tracks, o.poses().detach()
    mine = T.frame == k
    ij = np.floor(T.uv[mine].numpy()).astype(int)
    z = torch.as_tensor(o.gt_depth[k][ij[:, 1], ij[:, 0]], dtype=torch.float32)  # [M] the exact depth there
    n = int(mine.sum())
    for scale, spread, want in ((1.0, 0.0, 0.0), (1.7, 0.0, 0.0), (1.0, 0.1, 0.05)):
        zz = scale * z * (1 + spread * torch.linspace(-1, 1, n))  # [M]
        with torch.no_grad():
            o.points[T.track[mine]] = backproject(T.uv[mine], zz, P[k].expand(n, 4, 4), o.Ks[k].expand(n, 3, 3))
        d = o.depth_diagnostic(k)
        assert 0 <= d["depth_err_matched"] < 1 and d["depth_err_points"] == pytest.approx(want, abs=0.01), (scale, d)


def test_polish_restart_keeps_the_lower_cost_and_leaves_a_turned_basin(orbit96, fitted10):
    """cfg.polish_restart: a first solution with frames 5-9 turned 6 deg (as a wrong start and the frames chained
    after it leave them) is not kept: the second start, from the rotations that average every edge's own two-view
    rotation, ends below its tracks' cost and near the truth; asked to gain more (polish_restart_gain) it is refused
    and the first stays.  From a good first solution the second start finds the same minimum (whichever is kept,
    the poses stay).  The share gate (polish_restart_min_share) is not reached here: every observation valid under
    the first solution is valid under both (0.9997 of them when the fixture was fitted at min_loop_matches 20); the
    next test reaches it."""
    from ctnerf_lite.ctnerf import pose_errors, rotation_error_deg

    _, _, _, c2w = orbit96
    o = fitted10.fork(polish_iters=100, polish_field_iters=0)
    frames = sorted(o.active)
    o.lm_ba(frames, "polish")
    good = o.poses().detach().clone()
    bad = good.clone()
    turn = torch.as_tensor(cv2_rodrigues([0, np.radians(6.0), 0]), dtype=bad.dtype)
    for k in range(5, 10):
        bad[k, :3, :3] = bad[k, :3, :3] @ turn
    err = lambda P: pose_errors(P[frames].double().numpy(), c2w[frames])["rot_deg"]  # noqa: E731
    for k in frames:
        o.poses.set(k, bad[k])
    strict = o.fork()
    info = o.restart_polish(frames, bad, {})
    after = o.poses().detach()
    assert info["kept"] == "restart" and info["cost"][1] < info["cost"][0], info  # 2123 -> 297
    assert err(bad).max() > 3 and err(after).max() < 0.5, (err(bad), err(after))  # 6.02 -> 0.20 (the good: 0.20)
    share = info["obs"] / info["obs_first"]
    assert 0.95 <= share <= 1 and info["obs"] <= info["obs_second"], info  # 1.0 (0.9997 fitted at min_loop_matches 20)
    gain = 1 - info["cost"][1] / info["cost"][0]
    strict.cfg = strict.cfg.replace(polish_restart_gain=(1 + gain) / 2)  # the same two, asked to gain more than they do
    again = strict.restart_polish(frames, bad, {})
    assert again["cost"] == info["cost"] and again["kept"] == "first", again
    assert torch.equal(strict.poses().detach()[frames], bad[frames])
    for k in frames:
        o.poses.set(k, good[k])
    info = o.restart_polish(frames, bad, {})
    R = lambda P: P[frames, :3, :3].double().numpy()  # noqa: E731
    moved = rotation_error_deg(R(o.poses().detach()), R(good))
    assert moved.max() < 0.05, (info, moved)


def test_polish_restart_refuses_a_second_solution_that_explains_fewer_observations(orbit96, fitted10):
    """cfg.polish_restart_min_share: a second start that leaves one frame far off (frame 9 turned 20 deg more than
    the averaged rotations put it; the BA cannot bring it back) ends cheaper on the observations valid under both
    solutions, which leave frame 9's out: its cost passes the gain gate, and only the share gate (0.74 of the
    first's observations compared, measured) keeps the first solution.  Without that gate the second is kept, and
    frame 9 with it, 20 deg off."""
    from ctnerf_lite.ctnerf import pose_errors

    _, _, _, c2w = orbit96
    o = fitted10.fork(polish_iters=100, polish_field_iters=0)
    frames = sorted(o.active)
    o.lm_ba(frames, "polish")
    bad = o.poses().detach().clone()
    turn = torch.as_tensor(cv2_rodrigues([0, np.radians(6.0), 0]), dtype=bad.dtype)
    for k in range(5, 10):  # a first solution in a turned basin, as in the test above
        bad[k, :3, :3] = bad[k, :3, :3] @ turn
        o.poses.set(k, bad[k])
    far = torch.as_tensor(cv2_rodrigues([np.radians(20.0), 0, 0]), dtype=torch.float64)
    err = lambda P: pose_errors(P[frames].double().numpy(), c2w[frames])["rot_deg"]  # noqa: E731
    for min_share in (o.cfg.polish_restart_min_share, 0.0):
        s = o.fork(polish_restart_min_share=min_share)
        averaged = s.averaged_start

        def second_start(fr, P, averaged=averaged):  # the averaged start, with frame 9 turned far off
            out = averaged(fr, P)
            out[9, :3, :3] = out[9, :3, :3] @ far
            return out

        s.averaged_start = second_start
        info = s.restart_polish(frames, bad, {})
        share = info["obs"] / info["obs_first"]
        assert share < 0.9 and info["cost"][1] < info["cost"][0] * (1 - s.cfg.polish_restart_gain), info
        after = err(s.poses().detach())
        if min_share > 0:
            assert info["kept"] == "first" and torch.equal(s.poses().detach()[frames], bad[frames]), info
        else:
            assert info["kept"] == "restart" and after[9] > 15 and after[:9].max() < 0.5, (info, after)


def test_polish_rounds_reach_a_fixed_point(orbit96, fitted10):
    """The final BA's rounds (noise, points and inliers re-estimated from the last round's poses) stop where one
    more round turns no pose by more than polish_tol_deg; a single round (polish_rounds=1) stops short of it."""
    from ctnerf_lite.ctnerf import rotation_error_deg

    _, _, _, c2w = orbit96
    base, cfg = fitted10, fitted10.cfg
    frames = list(base.active)
    for rounds in (1, cfg.polish_rounds):
        o = base.fork(polish_iters=100, polish_rounds=rounds)
        entry = o.lm_ba(frames, "polish")
        assert entry["rounds"] <= rounds and entry["cost"][1] < entry["cost"][0]
        P = o.poses().detach().double().numpy()
        again = o.fork(polish_rounds=1)
        again.lm_ba(frames, "polish")
        turn = rotation_error_deg(again.poses().detach().double().numpy()[frames, :3, :3], P[frames, :3, :3]).max()
        if rounds > 1:
            assert entry["rounds"] < rounds and turn <= cfg.polish_tol_deg, (entry["round_turn_deg"], turn)
        else:
            assert turn > cfg.polish_tol_deg, turn  # measured: one round leaves the next one work to do
    # the rounds and iterations of one call (re-registration's BA after each frame it places) override the config's
    one = base.fork(polish_iters=100).lm_ba(frames, "lm", iters=7, rounds=1)
    assert one["rounds"] == 1 and one["steps"] <= 7, (one["rounds"], one["steps"])
    # which frames enter it: with polish_max_sampson_px=0 those that pass the registration checks (a frame tilted
    # by 1 deg, about 1.4 px across its epipolar lines, stays out and keeps its tilt); the default 2 px lets it in
    # and the BA brings it back
    tilted = base.fork(polish_iters=100, polish_field_iters=0)
    P5 = tilted.poses([5])[0].detach().clone()
    P5[:3, :3] = P5[:3, :3] @ torch.as_tensor(cv2_rodrigues([np.radians(1.0), 0, 0]), dtype=P5.dtype)
    tilted.poses.set(5, P5)
    for tol, n_in in ((0.0, 9), (2.0, 10)):
        o = tilted.fork(polish_max_sampson_px=tol)
        assert o.polish()["frames"] == n_in
        err = pose_errors(o.poses().detach().double().numpy()[frames], c2w[frames])["rot_deg"][5]
        assert (err < 0.3) if tol else (err > 0.8), (tol, err)


def test_reregistration_places_a_part_joined_only_through_a_failed_frame_again(orbit96, fitted10):
    """lego's failure, made on purpose: frames 5-9 turned by 2 deg as one rigid part about frame 5's centre (their
    matches among themselves still agree), frame 5 tilted 3 deg more, and no edge left between 0-4 and 6-9.  Frame
    5 fails its check and 6-9 are not connected to the main part 0-4.  Re-registration places 5, then 6-9, by
    PnP on the points of the frames already placed, each followed by a short sparse BA: every frame registered,
    each within 0.3 deg.  When PnP may place none (min inliers out of reach) every pose stays as it was."""
    _, _, _, c2w = orbit96
    o = fitted10.fork(polish_iters=100)
    o.edges = [e for e in o.edges if not (min(e) <= 4 and max(e) >= 6)]
    P = o.poses().detach().double()
    turn = torch.as_tensor(cv2_rodrigues([0, np.radians(2.0), 0]), dtype=torch.float64)
    for k in range(5, 10):
        Pk = P[k].clone()
        Pk[:3, :3] = turn @ P[k, :3, :3]
        Pk[:3, 3] = P[5, :3, 3] + turn @ (P[k, :3, 3] - P[5, :3, 3])
        if k == 5:
            Pk[:3, :3] = Pk[:3, :3] @ torch.as_tensor(cv2_rodrigues([np.radians(3.0), 0, 0]), dtype=torch.float64)
        o.poses.set(k, Pk.float())
    q = {r["frame"]: r for r in o.quality()}
    assert [k for k in q if q[k]["registered"]] == [0, 1, 2, 3, 4], {k: q[k]["reason"] for k in q}
    assert "not connected to the main reconstruction" in q[7]["reason"]
    stuck = o.fork(reregister_min_inliers=10**6)
    P0 = stuck.poses().detach().clone()
    entry = stuck.reregister()
    assert entry["placed"] == [] and not entry["kept"] and torch.equal(stuck.poses().detach(), P0)
    entry = o.reregister()
    assert entry["kept"] and entry["registered"] == [5, 10] and entry["placed"][0] == 5, entry
    assert sorted(entry["placed"]) == [5, 6, 7, 8, 9] and "re-registered at the end by PnP" in o.init_info[7]
    assert all(r["registered"] for r in o.quality())
    err = pose_errors(o.poses().detach().double().numpy(), c2w[:10])["rot_deg"]
    undamaged = pose_errors(P.numpy(), c2w[:10])["rot_deg"]  # the fit before the damage: worst 0.38 deg, measured
    assert err.max() < 0.3 and err.max() <= undamaged.max(), (err, undamaged)  # damaged: 2 deg and more


def test_register_and_polish_runs_again_only_while_frames_fail(fitted10):
    """The end of the schedule: re-registration, then the final BA, again while frames fail the checks and until a
    re-registration keeps nothing.  Frame 9 turned by 20 deg fails; the first pass places it again, every frame
    passes, no second pass.  A frame PnP cannot place (min inliers out of reach) gets a second re-registration,
    which keeps nothing, and no second BA; with reregister_passes=1 none."""
    def damaged(**kw):
        o = fitted10.fork(polish_iters=100, polish_field_iters=0, **kw)
        P9 = o.poses([9])[0].detach().clone()
        P9[:3, :3] = P9[:3, :3] @ torch.as_tensor(cv2_rodrigues([0, np.radians(20.0), 0]), dtype=P9.dtype)
        o.poses.set(9, P9)
        assert not {r["frame"]: r for r in o.quality()}[9]["registered"]
        return o

    def stages(o, n0):
        return [e["stage"] for e in o.log[n0:]]

    o = damaged()
    n0 = len(o.log)
    entries = o.register_and_polish()
    assert [e["placed"] for e in entries] == [[9]] and entries[0]["kept"], entries
    assert stages(o, n0) == ["lm", "reregister", "polish", "polish_restart_centres", "polish_restart"] and \
        all(r["registered"] for r in o.quality())
    for passes, expected in ((2, ["reregister", "polish", "polish_restart_centres", "polish_restart", "reregister"]),
                             (1, ["reregister", "polish", "polish_restart_centres", "polish_restart"])):
        o = damaged(reregister_min_inliers=10**6, reregister_passes=passes)
        n0 = len(o.log)
        entries = o.register_and_polish()
        assert stages(o, n0) == expected and not any(e["kept"] for e in entries), stages(o, n0)


def test_reregistration_refuses_a_placement_its_matches_contradict(fitted10, monkeypatch):
    """A frame PnP places where its own matches to the placed frames say it is not (false tracks on repetitive
    texture) is refused: its placement and the BA after it are undone, exactly, and the log lists it; with
    reregister_verify off it is placed (and the final checks then undo the whole re-registration)."""
    import ctnerf_lite.ctnerf as C

    real = C.pnp_init
    turn = cv2_rodrigues([0, np.radians(30.0), 0])

    def wrong_pnp(X, p, K, **kw):  # the pose PnP finds, turned 30 deg
        res = real(X, p, K, **kw)
        if res is None:
            return None
        c2w = res[0].copy()
        c2w[:3, :3] = c2w[:3, :3] @ turn
        return c2w, res[1]

    o = fitted10.fork(reregister_iters=1, polish_iters=100, polish_field_iters=0)
    P9 = o.poses([9])[0].detach().clone()
    P9[:3, :3] = P9[:3, :3] @ torch.as_tensor(cv2_rodrigues([0, np.radians(20.0), 0]), dtype=P9.dtype)
    o.poses.set(9, P9)
    before = o.poses().detach().clone()
    monkeypatch.setattr(C, "pnp_init", wrong_pnp)
    e = o.fork().reregister()
    assert e["candidates"] == [9] and e["refused"] == [9] and e["placed"] == [] and not e["kept"], e
    f = o.fork()
    n0 = len(f.log)
    f.lm_ba = lambda *a, **k: None  # so that the poses after an undone placement can be compared exactly
    e = f.reregister()
    assert e["refused"] == [9] and torch.equal(f.poses().detach(), before) and len(f.log) == n0 + 1
    e = o.fork(reregister_verify=False).reregister()
    assert e["placed"] == [9] and e["refused"] == [] and not e["kept"], e


def test_dense_matcher_is_judged_by_sift_matches(fitted10):
    """With cfg.matcher 'dense' the checks count and judge the judge matcher's SIFT matches, never the flow that
    feeds the losses (flow on weak texture agrees with a wrong pose).  The same fit judged on the same SIFT matches
    passes as before; judged on 5 per pair it fails, every frame; a checkpoint is judged the same way."""
    from ctnerf_lite.ctnerf import quality_from_state

    before = [r["registered"] for r in fitted10.quality()]
    assert all(before)
    o = fitted10.fork(matcher="dense")
    o.judge_matcher = fitted10.matcher
    o.pairs = {k: tuple(t[:0] for t in v) for k, v in o.pairs.items()}  # the loss side holds nothing to judge by
    assert [r["registered"] for r in o.quality()] == before
    assert all(torch.equal(a, b) for k, v in o.sparse_pairs().items() for a, b in zip(v, fitted10.pairs[k]))
    o.judge, o.judge_matcher = {}, lambda i, j: tuple(a[:5] for a in fitted10.matcher(i, j))
    recs = o.quality()
    assert not any(r["registered"] for r in recs) and "verified matches" in recs[5]["reason"], recs[5]
    assert o.n_sparse(4, 5) == 5
    again = quality_from_state(o.state_dict(), o.Ks, o.cfg)
    assert [(r["frame"], r["registered"]) for r in again] == [(r["frame"], r["registered"]) for r in recs]


@pytest.mark.parametrize("n_rejected, failed, late, kept", [
    (6, [9], [0, 1, 2], [3, 4, 5, 6, 7, 8]),  # 6 of 16 sets dropped, a frame failed: the late ones go
    (6, [9], [4], [0, 1, 2, 3]),  # one in the middle: the parts 0-3 and 5-8 tie, the earlier stays
    (6, [], [0, 1, 2], list(range(10))),  # every frame registered: nothing changes
    (2, [9], [0, 1, 2], list(range(9))),  # 2 of 12 dropped (17 %): nothing changes
    (6, [9], [], list(range(9))),  # nothing placed late: nothing changes
])
def test_false_match_check_drops_late_placements_among_many_false_match_sets(n_rejected, failed, late, kept):
    """A chain of 10 frames (edges k-1, k+1) over 10 kept edges: with 6 more verified match sets dropped as false (6
    of 16, at least false_match_share 0.3) and a frame that failed, the frames re-registration placed at the end
    fail with the reason and the rest is judged again as one connected part; the failed frame keeps its own
    reason.  share 0: never."""
    from ctnerf_lite.config import get_config
    from ctnerf_lite.ctnerf import false_match_check

    share = get_config("lite").false_match_share
    assert share == 0.3

    def recs():
        return [{"frame": k, "registered": k not in failed, "reason": "own reason" if k in failed else "",
                 "edges": [j for j in (k - 1, k + 1) if 0 <= j < 10]} for k in range(10)]

    rejected = {(k, k + 10): 9.0 for k in range(n_rejected)}
    out = false_match_check(recs(), 10, rejected, share, late)
    assert [r["frame"] for r in out if r["registered"]] == kept
    if kept != [r["frame"] for r in recs() if r["registered"]]:
        assert all(out[k]["reason"] == "own reason" for k in failed)
        assert out[late[0]]["reason"].startswith("placed at the end by re-registration in a scene where 6 of 16 "
                                                 "verified match sets (38 %) disagree with the poses"), out[late[0]]
        assert "frames [9] failed" in out[late[0]]["reason"]
    if late == [4]:
        assert out[5]["reason"].startswith("not connected to the main reconstruction (frames [0..3] (4))")
    assert [r["registered"] for r in false_match_check(recs(), 10, rejected, 0.0, late)] == [k not in failed
                                                                                             for k in range(10)]


def test_false_match_check_judges_the_final_verdict_only(fitted10):
    """The fit of 10 frames with frame 9 turned 3 deg, frames 0-2 marked as placed by re-registration and as many
    match sets dropped as false as it keeps: the run's own judgement (re-registration's) fails frame 9 alone, the
    final verdict (the result's, and a checkpoint's judged again) also frames 0-2, naming frame 9; with
    false_match_share 0 the final verdict is the run's."""
    from ctnerf_lite.ctnerf import REREGISTERED, quality_from_state

    o = fitted10.fork()
    P = o.poses().detach()[9].clone()
    P[:3, :3] = torch.as_tensor(cv2_rodrigues([np.radians(3.0), 0, 0]), dtype=P.dtype) @ P[:3, :3]
    o.poses.set(9, P)
    for k in (0, 1, 2):
        o.init_info[k] = f"{o.init_info.get(k, '')}; {REREGISTERED} by PnP (20/30 inliers)"
    o.rejected = {(k, k + 100): 9.0 for k in range(len(o.edges))}  # as if half of the verified sets were false
    during = o.quality()
    assert [r["frame"] for r in during if not r["registered"]] == [9], [r["reason"] for r in during]
    final = o.quality(final=True)
    assert [r["frame"] for r in final if not r["registered"]] == [0, 1, 2, 9]
    assert final[0]["reason"].startswith("placed at the end by re-registration") and "frames [9] failed" in \
        final[0]["reason"]
    again = quality_from_state(o.state_dict(), o.Ks, o.cfg)
    assert [r["registered"] for r in again] == [r["registered"] for r in final]
    o.cfg = o.cfg.replace(false_match_share=0.0)
    assert [r["registered"] for r in o.quality(final=True)] == [r["registered"] for r in during]


def test_resume_is_exact_and_finished_runs_are_not_redone(orbit96):
    imgs, _, K, _ = orbit96
    cfg = get_config("smoke", **TINY, test_every=0)
    images = imgs[:7]
    states = []
    full = run(images, K, cfg, _matcher(imgs, cfg), checkpoint_fn=lambda s: states.append(s), progress=False)

    class Killed(Exception):
        pass

    saved = []

    def dies_after_frame_4(state):
        saved.append(state)
        if state["done_frames"] == 5:
            raise Killed

    with pytest.raises(Killed):
        run(images, K, cfg, _matcher(imgs, cfg), checkpoint_fn=dies_after_frame_4, progress=False)
    state = torch.load(_roundtrip(saved[-1]), weights_only=False)  # as if read back from checkpoint.pt
    resumed = run(images, K, cfg, _matcher(imgs, cfg), resume_state=state, progress=False)
    assert np.allclose(resumed.c2w, full.c2w, atol=1e-6)
    n_log = len(states[-1]["log"])
    again = run(images, K, cfg, _matcher(imgs, cfg), resume_state=states[-1], progress=False)
    assert len(again.log) == n_log and np.allclose(again.c2w, full.c2w)


def _roundtrip(state):
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return buf


def test_deterministic_for_a_seed(orbit96):
    imgs, _, K, _ = orbit96
    cfg = get_config("smoke", **TINY, test_every=0)
    a = run(imgs[:5], K, cfg, _matcher(imgs, cfg), progress=False)
    b = run(imgs[:5], K, cfg, _matcher(imgs, cfg), progress=False)
    assert np.array_equal(a.c2w, b.c2w)


def _moved(opt, stage):
    """Run ``stage``; -> (frames whose pose changed, whether the field changed, rotations changed per frame)."""
    P0 = opt.poses().detach().clone()
    F0 = [t.detach().clone() for t in opt.field.parameters()]
    opt.run_stage(stage)
    P1 = opt.poses().detach()
    moved = [k for k in range(opt.N) if (P1[k] - P0[k]).abs().max() > 1e-6]
    rot = [k for k in range(opt.N) if (P1[k, :3, :3] - P0[k, :3, :3]).abs().max() > 1e-6]
    return moved, any(not torch.equal(a, b) for a, b in zip(F0, opt.field.parameters())), rot


def test_each_stage_moves_what_its_spec_says(orbit96):
    """A Stage record is what runs: tracking moves only P_i with the field frozen; window BA the last n_window
    poses and the field; global BA every registered pose but the gauge frame 0; init's poses keep their
    rotations (translations move); BARF, which has no gauge, moves frame 0 too."""
    imgs, _, K, _ = orbit96
    cfg = get_config("smoke", test_every=0, **TINY)
    opt = make_optimiser(imgs[:6], K, cfg, _matcher(imgs, cfg))
    opt.initialise()
    for i in range(3, 6):
        opt.add_frame(i)
    assert opt.active == [0, 1, 2, 3, 4, 5]
    assert _moved(opt, opt.track_stage(5))[:2] == ([5], False)
    assert _moved(opt, opt.window_stage(5))[:2] == ([2, 3, 4, 5], True)
    assert _moved(opt, opt.global_stage(5))[:2] == ([1, 2, 3, 4, 5], True)
    moved, field, rot = _moved(opt, opt.init_stage())  # every registered frame, rotations held
    assert moved == [1, 2, 3, 4, 5] and field and rot == []
    barf = make_optimiser(imgs[:6], K, cfg.replace(method="barf"), _matcher(imgs, cfg))
    barf.fit()
    assert type(barf).__name__ == "BARF" and not torch.allclose(barf.poses([0])[0], torch.eye(4), atol=1e-5)
    assert opt.gauge_frame == 0 and torch.allclose(opt.poses([0])[0], torch.eye(4))


def test_too_few_frames(orbit96):
    imgs, _, K, _ = orbit96
    with pytest.raises(ValueError, match="too few frames"):
        run(imgs[:3], K, get_config("smoke"), _matcher(imgs, get_config("smoke")), progress=False)


def test_frame_without_correspondences_is_tracked_photometrically(orbit96):
    """The paper's chain (no deferral): a frame without matches is still tracked, by the photometric loss alone,
    and the run says so.  (With deferral, the default, it is deferred: test_unregistrable_frame_...)"""
    imgs, _, K, _ = orbit96
    images = imgs[:6].copy()
    images[4] = 0.0  # a black frame: no features at all
    cfg = get_config("smoke", **TINY, test_every=0, defer=False)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = run(images, K, cfg, _matcher(images, cfg), progress=False)
    msgs = [str(x.message) for x in w if "no correspondences" in str(x.message)]
    assert any("frame 4" in m and "photometric loss alone" in m for m in msgs)
    assert np.isfinite(res.c2w).all() and res.c2w.shape == (6, 4, 4)


def test_nan_loss_is_a_clear_error(orbit96):
    imgs, _, K, _ = orbit96
    images = imgs[:5].copy()
    images[1, 10:20] = np.nan
    cfg = get_config("smoke", **TINY, test_every=0)
    with pytest.raises(FloatingPointError, match="NaN/inf loss at frame .* stage init"):
        run(images, K, cfg, _matcher(imgs, cfg), progress=False)


def test_baselines_and_ablations_run(orbit96):
    imgs, _, K, _ = orbit96
    for over in (dict(method="barf"), dict(method="cf-nerf"), dict(use_reproj=False), dict(use_tracking=False),
                 dict(edges="loop", track_init="previous", init_rot="fixed")):
        cfg = get_config("smoke", **TINY, test_every=0, **over)
        res = run(imgs[:5], K, cfg, _matcher(imgs, cfg), progress=False)
        assert np.isfinite(res.c2w).all()
        stages = {e["stage"] for e in res.log}
        if over.get("method") == "barf":
            assert stages == {"barf"}
        if over.get("method") == "cf-nerf":
            assert "window" not in stages and all(e["reproj"] == 0 for e in res.log)
            assert "keyframes" not in stages  # photometric-only runs chain every frame
        if over.get("use_tracking") is False:
            assert "track" not in stages


def test_cli_run_contract(tmp_path, capsys):
    from ctnerf_lite.cli import main

    data = write_synthetic(tmp_path / "data", "orbit", 10, (64, 48))
    out = tmp_path / "out"
    args = ["run", str(data), "--out", str(out), "--preset", "smoke", "--max-frames", "9"]
    # a 64x48 toy run has too few matches to pass the registration checks (each tested on its own); the
    # contract here is the files, so the checks (and the deferral that uses them) are switched off
    args += [f"--set={k}={v}" for k, v in TINY.items()] + ["--set=quality_min_matches=0",
                                                           "--set=quality_max_sampson_px=1e9", "--set=defer=false",
                                                           "--set=mv_check=false", "--set=scale_min_tracks=0",
                                                           "--set=scale_max_ratio=0", "--set=twoview_max_ratio=0"]
    assert main(args) == 0
    for f in ("transforms.json", "checkpoint.pt", "log.jsonl", "config.json", "metrics.json"):
        assert (out / f).is_file(), f
    tj = json.loads((out / "transforms.json").read_text())
    src = json.loads((data / "transforms.json").read_text())
    assert [f["file_path"] for f in tj["frames"]] == [f["file_path"] for f in src["frames"][:9]]
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert {"frame", "stage", "iterations", "photo", "reproj", "seconds"} <= set(log[0])
    assert json.loads((out / "config.json").read_text())["beta_init"] == TINY["beta_init"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 9 and len(metrics["rot_deg"]) == 9
    assert metrics["align_rot_sd_deg"] >= 0  # how firmly the centres fix the alignment (test_geometry checks it)
    assert 0 <= metrics["rel_rot_mean_deg"] < 180
    # the written poses open as a scene (images resolved next to the data)
    (out / "images").symlink_to(data / "images")
    est = load_scene(out)
    assert est.c2w.shape == (9, 4, 4)
    # a second run into the same folder needs --resume; with it, a finished run is not redone
    assert main(args) == 2
    capsys.readouterr()
    assert main(args + ["--resume"]) == 0
    assert "finished" in capsys.readouterr().out
    # resuming with other settings is refused
    assert main(args + ["--resume", "--set=beta_post=99"]) == 2


def _points_and_view(seed=0, n=300):
    """Random 3D points in front of camera 1 (identity) and a second camera turned by ~10 deg."""
    rng = np.random.default_rng(seed)
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    X = np.concatenate([rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(2, 5, (n, 1))], 1)
    c2w = compose_update(torch.eye(4, dtype=torch.float64),
                         torch.tensor([0.4, -0.05, 0.1, 0.03, -0.17, 0.05], dtype=torch.float64)).numpy()
    xc = (X - c2w[:3, 3]) @ c2w[:3, :3]
    p = (xc @ K.T)[:, :2] / xc[:, 2:3]
    q = (X @ K.T)[:, :2] / X[:, 2:3]
    return K, X, q, p, c2w, rng


def test_pose_inits_recover_a_known_pose():
    """PnP, the essential matrix and the centre-given-rotation solver on exact synthetic data with 30 % outliers."""
    K, X, q, p, c2w, rng = _points_and_view()
    bad = rng.random(len(p)) < 0.3
    p_noisy = p + rng.normal(0, 0.2, p.shape)
    p_noisy[bad] += rng.uniform(-30, 30, (bad.sum(), 2))
    est, n_inl = pnp_init(X, p_noisy, K)
    # measured: 0.03 deg, 0.0008, 69.7 % inliers of the 69.3 % true ones
    assert rotation_error_deg(est[:3, :3], c2w[:3, :3]) < 0.1 and np.linalg.norm(est[:3, 3] - c2w[:3, 3]) < 0.003
    assert n_inl >= 0.65 * len(X)
    rel, depth, _, X_tri = essential_init(q, p_noisy, K)  # unit baseline: only the direction of translation is known
    assert rotation_error_deg(rel[:3, :3], c2w[:3, :3]) < 0.3  # measured 0.15 deg
    t = c2w[:3, 3] / np.linalg.norm(c2w[:3, 3])
    assert np.degrees(np.arccos(np.clip(rel[:3, 3] @ t, -1, 1))) < 1.5  # measured 0.49 deg
    assert len(X_tri) >= 0.65 * len(X) and abs(depth * np.linalg.norm(c2w[:3, 3]) - np.median(X[:, 2])) < 0.08
    C, n_c = centre_given_rotation(X, p_noisy, K, c2w[:3, :3])
    assert np.linalg.norm(C - c2w[:3, 3]) < 0.006 and n_c >= 0.65 * len(X)  # measured 0.0021
    assert centre_given_rotation(X[:4], p[:4], K, c2w[:3, :3]) is None  # too few points


def test_essential_init_where_usac_raises_uses_ransac(monkeypatch):
    """OpenCV's USAC can stop on an assertion for a near-planar match set (tests/test_matchers.py); there each
    essential-matrix fit comes from classic RANSAC at the same threshold, and the known pose is still recovered."""
    import cv2

    from ctnerf_lite.ctnerf import ESSENTIAL_FITS

    K, X, q, p, c2w, rng = _points_and_view()
    real, calls = cv2.findEssentialMat, []

    def usac_raises(a, b, K_, method, prob, px):
        calls.append((method, px))
        if method != cv2.RANSAC:
            raise cv2.error("setModelParameters: !model.empty()")
        return real(a, b, K_, method, prob, px)

    monkeypatch.setattr(cv2, "findEssentialMat", usac_raises)
    rel, _, n_inl, _ = essential_init(q, p + rng.normal(0, 0.2, p.shape), K)
    assert calls == [c for px, m in ESSENTIAL_FITS for c in ((getattr(cv2, m), px), (cv2.RANSAC, px))]
    assert rotation_error_deg(rel[:3, :3], c2w[:3, :3]) < 0.3 and n_inl >= 0.9 * len(X)


def test_essential_init_on_a_slow_start_towards_a_wall_finds_the_precise_fit(monkeypatch):
    """Frames 0 and 6 of synth_walk_start (a forward walk that starts slowly, a wall ahead): SIFT's matches sit
    0.05 px from the true epipolar lines, so every model within 1 px of them counts them all as inliers, and the
    single 1 px fit the project used came out 3.6 deg and ~80 deg off in rotation and baseline direction (at
    0.11 px).  The choice among tighter fits by median Sampson error recovers the pose."""
    import ctnerf_lite.ctnerf as C
    from ctnerf_lite.matchers import match_sift
    from data_tools.synth import intrinsics, render, scene_spec, trajectory

    spec = scene_spec("room", 32)
    c2w = trajectory("walk", 300, 32, spec)[[0, 6]]
    K = intrinsics(160, 120)
    (img0, _), (img6, _) = (render(K, P, 160, 120, 3, spec) for P in c2w)
    q, p, _ = match_sift(img0, img6)
    rel = np.linalg.inv(c2w[0]) @ c2w[1]

    def errors(r):  # -> (rotation deg, baseline direction deg, median Sampson px)
        t = r[0][:3, 3] @ rel[:3, 3] / np.linalg.norm(rel[:3, 3])
        d = C._essential_sampson_px(_E(r[0]), q, p, K)
        return rotation_error_deg(r[0][:3, :3], rel[:3, :3]), np.degrees(np.arccos(np.clip(t, -1, 1))), np.median(d)

    rot, base, px = errors(essential_init(q, p, K))
    assert rot < 0.2 and base < 5 and px < 0.07, (rot, base, px)  # measured 0.01 deg, 1 deg, 0.05 px
    monkeypatch.setattr(C, "ESSENTIAL_FITS", C.ESSENTIAL_FITS[:1])  # the single 1 px fit
    rot1, base1, px1 = errors(essential_init(q, p, K))
    assert rot1 > 1 and base1 > 30 and px1 > 1.5 * px, (rot1, base1, px1)  # measured 3.6 deg, 79 deg, 0.11 px


def _E(c2w: np.ndarray) -> np.ndarray:
    """The essential matrix x2^T E x1 = 0 of camera 2 at c2w [4,4] in camera 1's frame."""
    R, C = c2w[:3, :3], c2w[:3, 3]
    t = -R.T @ C  # world (camera 1) -> camera 2: x2 = R^T x1 + t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R.T


def test_translation_given_rotation_recovers_the_baseline_direction():
    """Known rotation, 30 % outliers: the direction of the baseline comes back, and a rotation 5 deg off explains
    far fewer matches (what the init's loop check weighs)."""
    K, X, q, p, c2w, rng = _points_and_view()
    bad = rng.random(len(p)) < 0.3
    p_noisy = p + rng.normal(0, 0.2, p.shape)
    p_noisy[bad] += rng.uniform(-30, 30, (bad.sum(), 2))
    t, n = translation_given_rotation(q, p_noisy, K, K, c2w[:3, :3])
    t_true = c2w[:3, 3] / np.linalg.norm(c2w[:3, 3])
    assert np.degrees(np.arccos(min(abs(t @ t_true), 1.0))) < 1.0  # measured 0.2 deg (sign is not fixed)
    assert (~bad).sum() * 0.9 <= n <= (~bad).sum() + 0.05 * len(p)
    off = c2w[:3, :3] @ cv2_rodrigues([0, np.radians(5), 0])
    assert translation_given_rotation(q, p_noisy, K, K, off)[1] < 0.5 * n
    assert translation_given_rotation(q[:4], p[:4], K, K, c2w[:3, :3]) is None


@pytest.mark.parametrize("n_poses", [1, 7])
def test_batched_sampson_equals_one_pose_at_a_time(n_poses):
    """translation_given_rotation scores all its RANSAC samples at once (kornia's F with the points shared by every
    model): each row equals :func:`sampson_px` of that one pose, to 1e-9 relative, with two different K."""
    from ctnerf_lite.ctnerf import _sampson_px_models, sampson_px

    K, X, q, p, c2w, rng = _points_and_view()
    K2 = K.copy()
    K2[0, 0] *= 1.2
    ts = rng.normal(size=(n_poses, 3))
    ts /= np.linalg.norm(ts, axis=1, keepdims=True)
    qt, pt = torch.as_tensor(q, dtype=torch.float64), torch.as_tensor(p + rng.normal(0, 2, p.shape))
    Kt, K2t = torch.as_tensor(K, dtype=torch.float64), torch.as_tensor(K2, dtype=torch.float64)
    got = _sampson_px_models(qt, pt, c2w[:3, :3], ts, Kt, K2t)  # [H, M]
    assert got.shape == (n_poses, len(q))
    for h, t in enumerate(ts):
        pose = torch.eye(4, dtype=torch.float64)
        pose[:3, :3], pose[:3, 3] = torch.as_tensor(c2w[:3, :3]), torch.as_tensor(t)
        ref = sampson_px(qt, pt, torch.eye(4, dtype=torch.float64), pose, Kt, K2t).numpy()
        np.testing.assert_allclose(got[h], ref, rtol=1e-9, atol=1e-12)


def _three_views(seed=0, n=300):
    """Points seen by three cameras a little apart, exact matches with 0.2 px noise: (K, c2w [3,4,4], pairs)."""
    rng = np.random.default_rng(seed)
    K = np.array([[120.0, 0, 80], [0, 120.0, 60], [0, 0, 1]])
    X = np.concatenate([rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(2, 5, (n, 1))], 1)
    c2w = np.stack([np.eye(4)] + [compose_update(torch.eye(4, dtype=torch.float64), torch.tensor(
        [0.3 * k, -0.05 * k, 0.05, 0.02, -0.12 * k, 0.03 * k], dtype=torch.float64)).numpy() for k in (1, 2)])
    pairs = {}
    for a, b in ((0, 1), (1, 2), (0, 2)):
        qa, pb = _project_matches(X, c2w[a], c2w[b], K)
        pairs[(a, b)] = (qa + rng.normal(0, 0.2, qa.shape), pb + rng.normal(0, 0.2, pb.shape))
    return K, c2w, pairs


@pytest.mark.parametrize("wrong", [(0, 1), (1, 2), (0, 2)])
def test_init_loop_leaves_out_the_edge_the_other_two_contradict(wrong):
    """Three exact two-view solutions close their loop; one turned by 15 deg opens it by 15 deg, and it is the
    edge left out (its matches fit the other two's rotation; theirs do not fit one built from it)."""
    K, c2w, pairs = _three_views()
    rels = {(a, b): np.linalg.inv(c2w[a]) @ c2w[b] for a, b in pairs}
    res = init_loop(rels, pairs, {0: K, 1: K, 2: K})
    assert res["loop_deg"] < 1e-6
    rels[wrong] = rels[wrong].copy()
    rels[wrong][:3, :3] = rels[wrong][:3, :3] @ cv2_rodrigues([0.1, np.radians(15), 0.0]) @ cv2_rodrigues([-0.1, 0, 0])
    res = init_loop(rels, pairs, {0: K, 1: K, 2: K})
    assert abs(res["loop_deg"] - 15) < 0.5 and res["drop"] == wrong, res
    assert res["loss"][wrong] < 0 and all(v > 0.3 for e, v in res["loss"].items() if e != wrong), res


def test_init_places_the_first_frames_around_a_wrong_first_pair(orbit96, monkeypatch):
    """cfg.init_loop_deg: when frames 0-1's two-view rotation is wrong (turned 20 deg, as a repetitive texture's
    essential matrix can be), frame 2 is placed from frame 0 and frame 1 from frame 2, and both keep their true
    rotations; with the check off the wrong rotation fixes frames 1 and 2; within the threshold nothing changes."""
    imgs, _, K, gt = orbit96
    cfg = get_config("smoke", test_every=0, **TINY)
    rel_gt = lambda P: np.linalg.inv(P[0]) @ P  # noqa: E731
    true = rel_gt(gt[:3])

    def build(deg, turn):
        opt = make_optimiser(imgs[:3], K, cfg.replace(init_loop_deg=deg), _matcher(imgs, cfg))
        real = opt.two_view

        def turned(a, b):
            out = real(a, b)
            if (a, b) == (0, 1) and turn:
                out = (out[0].copy(),) + out[1:]
                out[0][:3, :3] = out[0][:3, :3] @ cv2_rodrigues([0, np.radians(20), 0])
            return out

        monkeypatch.setattr(opt, "two_view", turned)
        opt.initialise()
        return opt, rotation_error_deg(rel_gt(opt.poses().detach().double().numpy())[:, :3, :3], true[:, :3, :3])

    opt, err = build(10.0, True)
    assert "edge 0-1 left out" in opt.init_info["loop"] and err.max() < 1.0, (opt.init_info, err)  # 0.25, 0.18
    off, err_off = build(0.0, True)
    assert "loop" not in off.init_info and (err_off[1:] > 15).all(), err_off  # 20.3, 20.2: the chain carries it
    kept, err_kept = build(10.0, False)
    plain, err_plain = build(0.0, False)
    assert "chain kept" in kept.init_info["loop"] and err_kept.max() < 1.0  # 0.31, 0.21
    assert torch.equal(kept.poses().detach(), plain.poses().detach())


def test_best_track_init_runs_and_reports_its_choice(orbit96):
    imgs, _, K, _ = orbit96
    cfg = get_config("smoke", **TINY, test_every=0, track_init="best")
    res = run(imgs[:6], K, cfg, _matcher(imgs, cfg), progress=False)
    inits = [e["init"] for e in res.log if e["stage"] == "track"]
    # with the tracks on (the default) PnP on their triangulated points is a third candidate, and each report
    # names the winner and every candidate's median Sampson error
    assert len(inits) == 3 and all(s.split()[0] in ("pnp", "essential", "tracks") for s in inits), inits
    assert all(f"{c} " in s.split("median Sampson px")[1] for s in inits for c in ("pnp", "essential", "tracks"))
    res = run(imgs[:6], K, cfg.replace(tracks=False, ba_weight=0.0, ds_weight=0.0), _matcher(imgs, cfg),
              progress=False)
    inits = [e["init"] for e in res.log if e["stage"] == "track"]
    assert len(inits) == 3 and all(s.split()[0] in ("pnp", "essential") for s in inits), inits


def test_object_bounds_only_for_compact_objects():
    rng = np.random.default_rng(0)
    obj = rng.normal(0, 0.05, (500, 3)) + [0.02, 0, 1.0]  # a small object one unit ahead
    c, r, near, far = object_bounds(obj, max_radius=3.0)
    assert np.allclose(c, [0.02, 0, 1.0], atol=0.02) and 0.2 < r < 0.6
    assert near < 1 - r and far > 1 + r  # near and far bracket the box along the view axis
    inside = (np.abs(obj - c) <= r).all(1).mean()
    assert inside > 0.99
    room = np.concatenate([rng.uniform(-2, 2, (500, 2)), rng.uniform(0.4, 3.0, (500, 1))], 1)
    assert object_bounds(room, max_radius=3.0) is None


def test_auto_spacing_is_log_for_scene_bounds_and_inverse_for_an_object_box():
    """cfg.spacing 'auto' resolves by the box the run chose; an explicit spacing is kept for either box."""
    from types import SimpleNamespace

    from ctnerf_lite.ctnerf import Optimiser

    for spacing, object_box, want in [("auto", False, "log"), ("auto", True, "inverse"), ("log", True, "log"),
                                      ("inverse", False, "inverse")]:
        fake = SimpleNamespace(cfg=get_config("smoke", spacing=spacing))
        assert Optimiser.spacing(fake, object_box) == want


def test_object_box_gives_way_to_scene_bounds_once_the_tracks_leave_it():
    """check_bounds: an object box from init stays while at most object_max_outside of the tracks' points lie
    outside it; beyond that the configured scene bounds replace it (log spacing, the configured near / far), the
    field renders the same colour and density where the old box was, the log's next entry says so, and a box
    already replaced (or fixed bounds) is never touched again."""
    from ctnerf_lite.ctnerf import Optimiser

    cfg = get_config("smoke", plane_res=(32, 64), object_max_outside=0.1)
    opt = Optimiser(np.zeros((4, 24, 32, 3), np.float32), np.eye(3), cfg, matcher=None)
    c_old, r_old = torch.tensor([0.1, -0.05, 1.1]), 0.5
    opt.box = SceneBox(c_old, r_old, False, spacing="inverse")
    opt.near, opt.far = 0.4, 2.0
    opt.init_info["bounds"] = "object: box radius 0.50 at [0.1, -0.05, 1.1], near 0.40, far 2.00"
    g = torch.Generator().manual_seed(0)
    inside = c_old + (torch.rand(90, 3, generator=g) * 2 - 1) * 0.4  # [90, 3] within the box
    outside = c_old + torch.tensor([0.0, 0.0, 3.0]) + torch.rand(10, 3, generator=g)  # [10, 3] a wall behind it
    opt.points = torch.nn.Parameter(torch.cat([inside, outside[:9]]))  # 9 % outside: not more than the share
    opt.check_bounds(5)
    assert opt.box.radius == r_old and opt.near == 0.4 and opt.bounds_note is None
    opt.points = torch.nn.Parameter(torch.cat([inside[:80], outside]))  # 11 % outside: refuted
    x = c_old + (torch.rand(64, 3, generator=g) * 2 - 1) * 0.3  # [64, 3] world points inside the old box
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=g), dim=-1)
    with torch.no_grad():
        rgb0, sigma0 = opt.field(opt.box.normalise(x), d)
    opt.check_bounds(6)
    assert opt.box.radius == cfg.box_radius and torch.allclose(opt.box.center, torch.tensor([0.0, 0.0, 1.0]))
    assert (opt.near, opt.far, opt.box.spacing) == (cfg.near, cfg.far, "log")
    assert opt.init_info["bounds"].startswith("scene from frame 6 (11% of 90") and opt.bounds_note
    with torch.no_grad():
        rgb1, sigma1 = opt.field(opt.box.normalise(x), d)
    # the planes were resampled (bilinear of bilinear): close, not equal, and far closer than a fresh field
    assert torch.allclose(rgb1, rgb0, atol=0.02) and (sigma1 - sigma0).abs().max() < 0.05 * sigma0.abs().max()
    before = opt.box
    opt.points = torch.nn.Parameter(outside)
    opt.check_bounds(7)  # scene bounds now: nothing more to give way
    assert opt.box is before


def test_scene_box_switches_on_contraction_once_the_tracks_leave_it():
    """check_bounds with scene bounds and scene_max_outside < 1: more than that share of the points beyond the box
    (a far wall) switches contraction on (the same box, now the inner 3/4 of the planes) and moves far out to hold
    the points' depths; the field is unchanged inside the box; with the default (1) nothing happens."""
    from ctnerf_lite.ctnerf import Optimiser, Tracks, project

    g = torch.Generator().manual_seed(0)
    near_pts = torch.tensor([0.0, 0.0, 1.0]) + (torch.rand(80, 3, generator=g) * 2 - 1)  # [80, 3] in the box
    wall = torch.cat([torch.rand(20, 2, generator=g) * 8 - 4, torch.full((20, 1), 20.0)], 1)  # [20, 3] z = 20
    for share, switches in [(1.0, False), (0.1, True)]:
        cfg = get_config("smoke", plane_res=(32, 64), scene_max_outside=share)
        opt = Optimiser(np.zeros((4, 24, 32, 3), np.float32), np.eye(3), cfg, matcher=None)
        opt.points = torch.nn.Parameter(torch.cat([near_pts, wall]))
        opt.tracks = Tracks(torch.zeros(100, dtype=torch.long), torch.zeros(100, 2), torch.arange(100), 100)
        x = torch.tensor([0.0, 0.0, 1.0]) + (torch.rand(64, 3, generator=g) * 2 - 1) * 0.9  # [64, 3] inside
        d = torch.nn.functional.normalize(torch.randn(64, 3, generator=g), dim=-1)
        with torch.no_grad():
            rgb0, sigma0 = opt.field(opt.box.normalise(x), d)
        opt.check_bounds(5)
        assert opt.box.contract == switches and opt.box.radius == cfg.box_radius
        if not switches:
            assert opt.far == cfg.far and "bounds" not in opt.init_info
            continue
        _, z = project(opt.points.detach(), opt.poses([0] * 100), opt.Ks[[0] * 100])
        assert opt.far == pytest.approx(1.2 * float(z.detach().quantile(0.98))) and opt.far > 20
        assert opt.init_info["bounds"].startswith("contracted from frame 5 (20% of 100")
        with torch.no_grad():
            rgb1, sigma1 = opt.field(opt.box.normalise(x), d)
        assert torch.allclose(rgb1, rgb0, atol=0.02) and (sigma1 - sigma0).abs().max() < 0.05 * sigma0.abs().max()
        opt.check_bounds(6)  # contracted: nothing more to do
        assert opt.init_info["bounds"].startswith("contracted from frame 5")


def test_paper_schedule_flag_sets_every_lever_and_explicit_flags_win():
    from ctnerf_lite.cli import build_parser, config_from_args
    from ctnerf_lite.config import PAPER_SCHEDULE

    cfg = config_from_args(build_parser().parse_args(["run", "DATA", "--out", "OUT", "--paper-schedule"]))
    assert all(getattr(cfg, k) == v for k, v in PAPER_SCHEDULE.items())
    default = get_config("lite")
    assert any(getattr(default, k) != v for k, v in PAPER_SCHEDULE.items())  # the flag changes something
    cfg = config_from_args(build_parser().parse_args(["run", "D", "--out", "O", "--paper-schedule", "--edges", "loop",
                                                      "--set", "epipolar_weight=1.5"]))
    assert cfg.edges == "loop" and cfg.epipolar_weight == 1.5 and cfg.track_init == "previous"


def test_every_command_line_option_says_what_it_does_and_names_its_choices_and_default():
    """`ctnerf-lite CMD --help` explains every argument; an option with choices names each of them, and where its
    help calls one "the default" that is the preset's (the run's options default to the config's fields)."""
    import argparse

    from ctnerf_lite.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    field = {"--edges": "edges", "--track-init": "track_init", "--init-rot": "init_rot"}
    for cmd, p in sub.choices.items():
        assert "--help" in p.format_help()  # renders (a stray % in a help string would raise here)
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            name = f"{cmd} {a.option_strings[0] if a.option_strings else a.dest}"
            assert a.help and len(a.help) > 10, f"{name}: no help"
            for c in a.choices or []:
                assert c in a.help, f"{name}: help does not name choice {c!r}"
            if a.option_strings and a.option_strings[0] in field and cmd == "run":
                chosen = [c for c in a.choices if f"{c} (" in a.help and "the default" in
                          a.help.split(f"{c} (", 1)[1].split(")", 1)[0]]
                assert chosen == [getattr(get_config("lite"), field[a.option_strings[0]])], name


def test_per_frame_intrinsics_recover_poses():
    """Frames with different focal lengths (a zooming camera): run() takes K [N,3,3] and recovers the poses; the
    same images with one shared K (the wrong one for half the frames) do measurably worse."""
    from data_tools.synth import intrinsics, render, trajectory

    n, W, H = 8, 96, 72
    c2w = trajectory("orbit", 30, seed=0)[:n]
    Ks = np.stack([intrinsics(W, H, 60.0 if i % 2 == 0 else 50.0) for i in range(n)])
    imgs = np.stack([render(Ks[i], c2w[i], W, H, ss=2)[0] for i in range(n)])
    cfg = get_config("smoke", test_every=0)
    good = pose_errors(run(imgs, Ks, cfg, _matcher(imgs, cfg), progress=False).c2w, c2w)
    bad = pose_errors(run(imgs, Ks[0], cfg, _matcher(imgs, cfg), progress=False).c2w, c2w)
    assert good["rot_mean"] <= 1.0 and good["trans_rel"] <= 0.02, (good["rot_mean"], good["trans_rel"])
    assert bad["rot_mean"] > 2 * good["rot_mean"], (bad["rot_mean"], good["rot_mean"])


def test_unregistrable_frame_is_reported_and_left_out(orbit96, tmp_path, capsys):
    """A frame of another scene in the middle of a sequence: no verified matches, so report.json names it with the
    reason, transforms.json leaves it out, stderr says so; the other frames are registered and still accurate."""
    from ctnerf_lite.cli import main
    from data_tools.synth import make_scene as mk

    imgs, _, K, c2w = orbit96
    images = imgs[:8].copy()
    images[5] = mk("orbit", 30, (96, 72), seed=4, ss=1, variant="repetitive")[0][17]  # an unrelated image
    cfg = get_config("smoke", test_every=0)
    res = run(images, K, cfg, _matcher(images, cfg), progress=False)
    q = {r["frame"]: r for r in res.quality}
    assert not q[5]["registered"] and "deferred" in q[5]["reason"] and "verified matches" in q[5]["reason"], q[5]
    assert res.registered == [0, 1, 2, 3, 4, 6, 7], [(r["frame"], r["reason"]) for r in res.quality]
    assert [e["frame"] for e in res.log if e["stage"] == "defer"] == [5]  # deferred when it came, never chained
    assert not np.isfinite(res.c2w[5]).any() and np.isfinite(np.delete(res.c2w, 5, 0)).all()  # no pose, no guess
    assert all(5 not in e[:2] for e in res.edges)  # its matches never enter a loss
    assert "frame 5" not in " ".join(str(e.get("init")) for e in res.log if e["frame"] == 6)
    keep = res.registered
    err = pose_errors(res.c2w[keep], c2w[keep])
    assert err["rot_mean"] <= 1.0, err["rot_mean"]  # the rest is unaffected (before the final BA: 0.37, clean 0.35)
    # through the CLI: the frame is named on stderr and in report.json, and absent from transforms.json
    data = tmp_path / "data"
    write_synthetic(data, "orbit", 8, (96, 72), arc_deg=96.0)  # the first 8 frames of the 30-frame orbit
    import cv2

    cv2.imwrite(str(data / "images" / "frame_00005.png"), np.round(images[5][..., ::-1] * 255).astype(np.uint8))
    out = tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "--preset", "smoke"]) == 0
    err_txt = capsys.readouterr().err
    assert "1 of 8 frames could not be registered" in err_txt and "frame_00005" in err_txt
    rep = json.loads((out / "report.json").read_text())
    assert rep["registered"] == 7 and rep["unregistered"][0]["name"] == "frame_00005"
    per = {r["frame"]: r for r in rep["per_frame"]}  # how firmly the final BA fixes each registered rotation
    assert "rot_sd_deg" not in per[5] and per[0]["rot_sd_deg"] == 0.0  # not in the BA; the gauge frame
    assert all(0 < per[k]["rot_sd_deg"] < 1 and 0 < per[k]["rel_rot_sd_deg"] < 1 for k in (1, 2, 3, 4, 6, 7))
    assert all(0 < per[k]["rel_centre_sd"] < 0.01 for k in (1, 2, 3, 4, 6, 7)), per  # each step's centre, / depth
    assert rep["centre_sd"]["relative_max"] == max(per[k]["rel_centre_sd"] for k in (1, 2, 3, 4, 6, 7))
    assert rep["rotation_sd_deg"]["relative_max"] == max(per[k]["rel_rot_sd_deg"] for k in (1, 2, 3, 4, 6, 7))
    tj = json.loads((out / "transforms.json").read_text())
    assert len(tj["frames"]) == 7 and all("frame_00005" not in f["file_path"] for f in tj["frames"])
    assert tj["ctnerf"]["unregistered"] == ["frame_00005"]


def _cut_sequence(data, orbit96, n_a: int, n_b: int):
    """A cut in a sequence, written to ``data``: frames 0..n_a-1 of one room, then n_b of another.  -> (names,
    the second room's poses [n_b,4,4])."""
    from data_tools.writers import save_transforms

    imgs, _, K, c2w = orbit96
    other, _, K2, c2w2 = make_scene("orbit", 30, (96, 72), seed=5)
    assert np.allclose(K, K2)
    images, poses = np.concatenate([imgs[:n_a], other[:n_b]]), np.concatenate([c2w[:n_a], c2w2[:n_b]])
    (data / "images").mkdir(parents=True)
    import cv2

    names = [f"frame_{k:05d}" for k in range(n_a + n_b)]
    for name, im in zip(names, images):
        cv2.imwrite(str(data / "images" / f"{name}.png"), np.round(im[..., ::-1] * 255).astype(np.uint8))
    save_transforms(data / "transforms.json", names, K, poses, (96, 72))
    return names, c2w2[:n_b]


def test_a_stretch_the_chain_never_reaches_is_reconstructed_as_a_part_of_its_own(orbit96, tmp_path, capsys):
    """A cut in the sequence: frames 0-6 of one room, then 7-13 of another.  Frames 7-13 match no posed frame, so
    each is deferred and never registered; after the run they are run again as a sequence of their own and come
    back as a second model, parts/1/transforms.json, within 1 deg of their truth (aligned on themselves: its axes
    and scale are its own).  transforms.json holds frames 0-6 alone, report.json lists the part, stderr says so,
    and part_min_frames=0 writes none (and removes an earlier run's)."""
    from ctnerf_lite.cli import main

    data = tmp_path / "data"
    names, c2w2 = _cut_sequence(data, orbit96, 7, 7)
    import shutil

    out = tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "--preset", "smoke"]) == 0
    err = capsys.readouterr().err
    rep = json.loads((out / "report.json").read_text())
    assert rep["registered"] == 7 and [u["frame"] for u in rep["unregistered"]] == list(range(7, 14))
    assert all(u["reason"].startswith("deferred and never registered") for u in rep["unregistered"])
    assert rep["parts"] == [{"part": 1, "file": "parts/1/transforms.json", "frames": names[7:],
                             "frame_index": list(range(7, 14))}], rep["parts"]
    assert "reconstructed in 2 parts" in err and "[7..13] (7)" in err and "parts/1/transforms.json" in err, err
    for src, dst in ((out / "transforms.json", "main.json"), (out / "parts" / "1" / "transforms.json", "part.json")):
        shutil.copy(src, data / dst)  # file_path as in the input: each reads back from beside the images
    assert load_scene(data / "main.json").names == names[:7]
    part = load_scene(data / "part.json")
    assert part.names == names[7:] and part.images.shape == (7, 72, 96, 3)
    assert pose_errors(part.c2w, c2w2)["rot_mean"] <= 1.0
    m = json.loads((out / "metrics.json").read_text())
    assert m["parts"][0]["frames"] == list(range(7, 14)) and m["parts"][0]["rot_mean_deg"] <= 1.0, m["parts"]
    assert m["rot_mean_deg"] <= 1.0  # the main part is unaffected
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [(e["frames"], e["registered"], e["kept"]) for e in log if e["stage"] == "rerun"] == [([7, 13], 7, True)]
    out2 = tmp_path / "out2"
    shutil.copytree(out, out2)
    (out2 / "checkpoint.pt").unlink()
    tiny = [f"--set={k}={v}" for k, v in TINY.items()]  # what is written is the point here, not the poses
    assert main(["run", str(data), "--out", str(out2), "--preset", "smoke", "--set=part_min_frames=0", *tiny]) == 0
    assert json.loads((out2 / "report.json").read_text())["parts"] == [] and not (out2 / "parts").exists()


def test_a_run_that_failed_names_its_largest_model_when_another_part_holds_more_frames(orbit96, tmp_path, capsys):
    """The cut after 4 frames of one room, then 7 of another: the main model (frames 0-3) holds too few of the 11
    frames, so the run fails (exit 1), and its error line names the other part, the larger model (frames 4-10),
    and where it was written."""
    from ctnerf_lite.cli import main

    data = tmp_path / "data"
    _cut_sequence(data, orbit96, 4, 7)
    out = tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "--preset", "smoke"]) == 1
    err = capsys.readouterr().err.splitlines()
    rep = json.loads((out / "report.json").read_text())
    assert rep["registered"] == 4 and [p["frame_index"] for p in rep["parts"]] == [list(range(4, 11))], rep["parts"]
    line = [x for x in err if x.startswith("ctnerf-lite: error:")]
    assert len(line) == 1 and "only 4 of 11 frames passed" in line[0], err
    assert f"its largest model is another part, frames [4..10] (7) in axes and a scale of their own: " \
           f"{out / 'parts/1/transforms.json'}" in line[0], line


def test_a_stretch_run_again_is_kept_as_a_part_when_enough_frames_pass_whatever_their_share(fitted10, monkeypatch):
    """Optimiser.rerun keeps the stretch's own model when at least part_min_frames, and more than n_init, of its
    frames pass its own verdict, as a split part is kept, even where that is fewer than half of the stretch (held-out
    synth_blurvideo at seed 1516: 7 of frames 15-29 passed at 0.24-0.70 deg and were dropped).  The sub-run is
    stubbed here: the rule, not the run, is under test."""
    from types import SimpleNamespace

    import ctnerf_lite.ctnerf as ctm

    o = fitted10.fork()
    block = list(range(10))  # a stretch of 10 frames: fewer than 5 is fewer than half
    n_init = o.cfg.n_init
    for passed, kept in ((list(range(n_init + 1)), True), (list(range(n_init)), False), ([1, 3, 5, 7], True)):
        c2w = np.tile(np.eye(4), (len(block), 1, 1))
        stub = SimpleNamespace(fit=lambda: None, log=[], result=lambda: SimpleNamespace(registered=passed, c2w=c2w))
        monkeypatch.setattr(ctm, "make_optimiser", lambda *a, **k: stub)
        part = o.rerun(block)
        assert o.log[-1]["stage"] == "rerun" and o.log[-1]["kept"] is kept and o.log[-1]["registered"] == len(passed)
        assert part == ([] if not kept else [dict(part[0], frames=[block[k] for k in passed])]), part
        assert ctm.too_few_registered(len(passed), len(block), n_init)  # each fewer than half of the stretch
    assert len(part[0]["c2w"]) == 4 and part[0]["kind"] == "rerun"
    o.cfg = o.cfg.replace(part_min_frames=6)  # and never below part_min_frames
    assert o.rerun(block) == [] and o.log[-1]["kept"] is False


def test_the_stretches_run_again_are_those_no_model_holds_cut_where_a_frame_cannot_register():
    """Optimiser.rerun_stretches on a 20-frame verdict (n_init 3: a stretch needs 4 frames).  Frames 0-1 pass, 2-8
    failed with their poses but frame 4 has too few matches to register whatever its pose: the stretch is cut
    there and 2-3 are too short, 5-8 runs.  Frames 9-11 are a part already kept; 12-16 were never reached
    (deferred); 17-19 pass.  Where false match sets abound only the never-reached stretch runs; a verdict that
    failed every frame runs nothing (that is the run itself, from the same start), nor does one cut at each
    weak frame into stretches too short."""
    from types import SimpleNamespace

    cfg = get_config("smoke")
    need = cfg.quality_min_matches
    rec = [{"frame": k, "registered": k in (0, 1, 17, 18, 19), "matches": need - 1 if k == 4 else need}
           for k in range(20)]
    for r in rec[12:17]:
        r["matches"] = 0  # a deferred frame's record counts its matches to the posed frames
    o = SimpleNamespace(cfg=cfg, train=list(range(20)), deferred={k: "no matches" for k in range(12, 17)})
    taken = {9, 10, 11}

    def stretches(q, abound=False, taken=taken):
        return Optimiser.rerun_stretches(o, q, taken, abound)

    assert stretches(rec) == [[5, 6, 7, 8], [12, 13, 14, 15, 16]]
    assert stretches(rec, abound=True) == [[12, 13, 14, 15, 16]]
    assert stretches(rec, taken=set()) == [[5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16]]
    o.deferred = {}
    failed = [dict(r, registered=False, matches=need) for r in rec]
    assert stretches(failed, taken=set()) == []
    weak = [dict(r, matches=need - 1 if r["frame"] % 4 == 0 else need) for r in failed]
    assert stretches(weak, taken=set()) == []
    late = weak[:15] + [dict(r, matches=need) for r in weak[15:]]  # frame 16 no longer weak
    assert stretches(late, taken=set()) == [[13, 14, 15, 16, 17, 18, 19]]
    assert Optimiser.rerun_stretches(SimpleNamespace(cfg=cfg.replace(part_min_frames=8), train=o.train, deferred={}),
                                     rec, taken, False) == []


def test_failed_reconstruction_exits_non_zero(tmp_path, capsys):
    """Most frames unregistrable (black): the run says the reconstruction failed and exits 1."""
    from ctnerf_lite.cli import main

    data = write_synthetic(tmp_path / "data", "orbit", 8, (64, 48))
    import cv2

    for k in range(3, 8):
        cv2.imwrite(str(data / "images" / f"frame_{k:05d}.png"), np.zeros((48, 64, 3), np.uint8))
    args = ["run", str(data), "--out", str(tmp_path / "out"), "--preset", "smoke"]
    assert main(args + [f"--set={k}={v}" for k, v in TINY.items()]) == 1
    err = capsys.readouterr().err
    assert "ctnerf-lite: error:" in err and "the reconstruction failed: only" in err and "of 8 frames" in err
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    bad = {u["frame"]: u["reason"] for u in rep["unregistered"]}
    assert set(range(3, 8)) <= set(bad) and all("verified matches" in bad[k] for k in range(3, 8))


def test_deferred_frame_is_registered_from_later_frames(orbit96):
    """Next-best view: frame 4 shares no matches with the frames before it (its matcher answers nothing there),
    only with later ones.  It is deferred when it comes, the chain goes on from frame 3, and a later retry
    registers it against frames 5, 6, ... — accurately, and without having started anyone else's pose."""
    imgs, _, K, c2w = orbit96
    images = imgs[:9]
    cfg = get_config("smoke", test_every=0, defer_retry_every=2)
    full = _matcher(images, cfg)
    empty = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    def matcher(i, j):
        return empty if (j == 4 and i < 4) else full(i, j)

    res = run(images, K, cfg, matcher, progress=False)
    stages = [(e["stage"], e["frame"]) for e in res.log if e["stage"] in ("defer", "undefer")]
    assert stages == [("defer", 4), ("undefer", 4)], stages
    assert res.registered == list(range(9)), [(r["frame"], r["reason"]) for r in res.quality]
    assert all(min(e[:2]) >= 4 for e in res.edges if 4 in e[:2])  # its edges are to later frames only
    err = pose_errors(res.c2w, c2w[:9])
    assert err["rot_deg"][4] <= 1.0 and err["rot_mean"] <= 1.0, err["rot_deg"]


def test_false_match_set_is_dropped_and_reported(orbit96):
    """Repetitive texture or a symmetric scene gives a pair matches that pass RANSAC yet belong to another place.
    Here the loop edge (0, 8) is fed the matches of pair (0, 1) (a rigid, self-consistent set, but 96 deg off):
    after tracking frame 8 its matches sit far off their epipolar lines, so the edge is dropped, listed with its
    error, and neither the losses nor the checks see it; with edge_max_sampson_px=0 it stays in.  A dropped edge
    that is back in use and agrees leaves the list."""
    imgs, _, K, c2w = orbit96
    images = imgs[:10]
    cfg = get_config("smoke", test_every=0)
    full = _matcher(images, cfg)

    def matcher(i, j):
        return full(0, 1) if (i, j) == (0, 8) else full(i, j)

    o = make_optimiser(images, K, cfg, matcher)
    o.fit()
    assert len(o.pair(0, 8)[0]) >= cfg.min_loop_matches  # enough to be taken as a loop edge
    assert (0, 8) in o.rejected and o.rejected[(0, 8)] > cfg.edge_max_sampson_px, o.rejected
    assert set(o.rejected) == {(0, 8)}, o.rejected  # no true edge was dropped
    assert (0, 8) not in o.edges and o.tracks is not None
    res = o.result()
    q = {r["frame"]: r for r in res.quality}
    assert q[8]["registered"] and q[8]["rejected_edges"] == [[0, o.rejected[(0, 8)]]], q[8]
    assert q[0]["rejected_edges"] == [[8, o.rejected[(0, 8)]]] and q[1]["rejected_edges"] == []
    assert res.registered == list(range(10)), [(r["frame"], r["reason"]) for r in res.quality]
    assert pose_errors(res.c2w, c2w[:10])["rot_mean"] <= 1.0
    state = o.state_dict()  # kept across a resume
    o2 = make_optimiser(images, K, cfg, matcher)
    o2.load_state_dict(state)
    assert o2.rejected == o.rejected
    e = next(e for e in o.edges if 9 in e and 8 not in e)  # frame 9's edge to an earlier, non-neighbour frame
    o.rejected[e] = 99.0  # as if a retry had added back an edge dropped under an earlier pose
    assert o.prune_edges(9) == [] and e in o.edges and set(o.rejected) == {(0, 8)}  # it agrees now: not listed
    keep = make_optimiser(images, K, get_config("smoke", test_every=0, edge_max_sampson_px=0), matcher)
    keep.initialise()
    for i in range(keep.done_frames, 9):
        keep.add_frame(i)
    assert (0, 8) in keep.edges and not keep.rejected


def _project_matches(X, c2w_a, c2w_b, K):
    """Exact matches of points X [M,3] between two cameras (numpy, pixel centres at +0.5 through K)."""
    out = []
    for P in (c2w_a, c2w_b):
        x = (X - P[:3, 3]) @ P[:3, :3]
        uv = x @ K.T
        out.append(uv[:, :2] / uv[:, 2:3])
    return out


def _exact_chain(edges, n: int, cap=None):
    """n cameras stepping 0.15 along x before 300 random points, and the exact matches of each edge (the first
    cap[edge] of them where given).  -> (K [3,3], c2w [n,4,4], {edge: (q, p, conf) tensors})."""
    from data_tools.synth import intrinsics

    rng = np.random.default_rng(5)
    K = intrinsics(96, 72, 60.0)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 8], (300, 3))
    c2w = np.repeat(np.eye(4)[None], n, 0)
    c2w[:, 0, 3] = 0.15 * np.arange(n)
    pairs = {}
    for a, b in edges:
        qa, qb = _project_matches(X, c2w[a], c2w[b], K)
        m = (cap or {}).get((a, b), len(X))
        pairs[(a, b)] = tuple(torch.as_tensor(t[:m], dtype=torch.float32) for t in (qa, qb, np.ones(len(X))))
    return K, c2w, pairs


def test_parts_joined_only_through_a_failed_frame_are_not_one_reconstruction():
    """Exact synthetic chain of 10 cameras with edges i-1 and i-2; frame 5's pose is 3 deg off, so it fails the
    pairwise check, and the edge that bridges it (4-6) is taken away: frames 0-4 and 6-9 both pass
    every check of their own, but nothing between registered frames ties them together.  The larger part stays
    registered; the other fails with the reason; frame 5 keeps its own.  With the bridge 4-6 kept, all of 0-4 and
    6-9 stay registered; of two parts of equal size the earlier one stays."""
    from ctnerf_lite.ctnerf import connected_check, frame_quality

    n = 10
    K, c2w, pairs = _exact_chain([(a, b) for a in range(n) for b in (a + 1, a + 2) if b < n], n)
    est = c2w.copy()
    est[5, :3, :3] = cv2_rodrigues([np.radians(3.0), 0, 0])  # a tilt: across the (horizontal) epipolar lines
    P, Ks = torch.as_tensor(est, dtype=torch.float32), torch.as_tensor(np.repeat(K[None], n, 0), dtype=torch.float32)

    def judge(edges):
        recs = frame_quality(P, Ks, pairs, edges, list(range(n)), 0.5, 50)
        return {r["frame"]: r for r in connected_check(recs)}

    bridged = list(pairs)  # 4-6 bridges frame 5
    r = judge(bridged)
    assert [k for k in r if r[k]["registered"]] == [0, 1, 2, 3, 4, 6, 7, 8, 9], {k: r[k]["reason"] for k in r}
    split = [e for e in bridged if e != (4, 6)]
    r = judge(split)
    assert [k for k in r if r[k]["registered"]] == [0, 1, 2, 3, 4]
    assert r[5]["reason"].startswith("pose inconsistent with its matches")
    for k in (6, 7, 8, 9):
        assert "not connected to the main reconstruction (frames [0..4] (5))" in r[k]["reason"], r[k]["reason"]
        assert "[6, 7, 8]" not in r[k]["reason"] and "[6..9] (4)" in r[k]["reason"]
    r = judge([e for e in split if e[0] != 4 and e[1] != 4])  # 0-3 (4 frames) against 6-9 (4): the earlier
    assert [k for k in r if r[k]["registered"]] == [0, 1, 2, 3] and "[6..9] (4)" in r[6]["reason"]
    recs = [{"frame": k, "registered": True, "edges": [k ^ 1]} for k in range(4)]  # 0-1 and 2-3: a tie
    assert [r["frame"] for r in connected_check(recs) if r["registered"]] == [0, 1]


def test_a_part_split_off_whole_is_judged_as_a_reconstruction_of_its_own():
    """Exact chain of 10 cameras (edges i-1, i-2), frame 5 3 deg off and the bridge 4-6 taken away, and frames 6-9
    moved together by a similarity (turned 42 deg, scaled 2.5x, shifted): their matches among themselves still
    agree with their poses, so they pass every check of their own and come back as one other part, while the main
    verdict is the same as without them.  A frame of the part tilted 3 deg on its own breaks it into pieces below
    cfg.part_min_frames (3): none is kept; part_min_frames 0 keeps none at all."""
    from ctnerf_lite.config import get_config
    from ctnerf_lite.ctnerf import judge_registration, other_parts

    n = 10
    edges = [(i, j) for i in range(n) for j in (i + 1, i + 2) if j < n and (i, j) != (4, 6)]
    K, c2w, pairs = _exact_chain(edges, n)
    est = c2w.copy()
    est[5, :3, :3] = cv2_rodrigues([np.radians(3.0), 0, 0])
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = cv2_rodrigues([0.2, np.radians(40.0), -0.1]), [3.0, -1.0, 2.0]
    for k in range(6, n):  # the part in axes and a scale of its own: x -> 2.5 R x + t
        est[k] = S @ est[k]
        est[k, :3, 3] = 2.5 * est[k, :3, 3] + (1 - 2.5) * S[:3, 3]
    Ks = torch.as_tensor(np.repeat(K[None], n, 0), dtype=torch.float32)
    cfg = get_config("lite", mv_check=False, verify_turn_deg=0)
    assert cfg.part_min_frames == 3

    def parts(P, **kw):
        recs = judge_registration(P, Ks, pairs, edges, list(range(n)), cfg)
        return recs, other_parts(P, Ks, pairs, edges, recs, cfg.replace(**kw))

    recs, found = parts(torch.as_tensor(est, dtype=torch.float32))
    assert [r["frame"] for r in recs if r["registered"]] == [0, 1, 2, 3, 4]
    assert all(recs[k]["part"] == [6, 7, 8, 9] for k in range(6, n)) and "part" not in recs[5]
    assert found == [[6, 7, 8, 9]]
    tilted = est.copy()
    tilted[8, :3, :3] = tilted[8, :3, :3] @ cv2_rodrigues([np.radians(3.0), 0, 0])
    assert parts(torch.as_tensor(tilted, dtype=torch.float32))[1] == []
    assert parts(torch.as_tensor(est, dtype=torch.float32), part_min_frames=0)[1] == []


def test_the_final_verdict_alone_splits_parts_tied_by_a_far_weak_link():
    """Exact chain of 10 cameras (edges i-1, i-2), frame 5 3 deg off and the bridge 4-6 taken away, but a far link
    1-8 with 30 exact matches: the run's own judgement (re-registration's counts) takes it as a join, the final
    verdict (cfg.link_min_matches 50) does not, and frames 6-9 fail naming the link."""
    from ctnerf_lite.config import get_config
    from ctnerf_lite.ctnerf import judge_registration

    n = 10
    edges = [(i, j) for i in range(n) for j in (i + 1, i + 2) if j < n and (i, j) != (4, 6)] + [(1, 8)]
    K, c2w, pairs = _exact_chain(edges, n, cap={(1, 8): 30})
    est = c2w.copy()
    est[5, :3, :3] = cv2_rodrigues([np.radians(3.0), 0, 0])
    P, Ks = torch.as_tensor(est, dtype=torch.float32), torch.as_tensor(np.repeat(K[None], n, 0), dtype=torch.float32)
    cfg = get_config("lite", mv_check=False, verify_turn_deg=0)  # 2 px of parallax an edge: tested on its own
    assert cfg.link_min_matches == 50
    during = judge_registration(P, Ks, pairs, list(pairs), list(range(n)), cfg, final=False)
    assert [r["frame"] for r in during if r["registered"]] == [0, 1, 2, 3, 4, 6, 7, 8, 9]
    final = {r["frame"]: r for r in judge_registration(P, Ks, pairs, list(pairs), list(range(n)), cfg)}
    assert [k for k in final if final[k]["registered"]] == [0, 1, 2, 3, 4]
    assert "far links with few matches (< 50: 1-8 (30))" in final[8]["reason"], final[8]["reason"]


@pytest.mark.parametrize("link_check, final, joined", [(True, True, False), (False, True, True), (True, False, True)])
def test_a_link_whose_own_matches_disagree_does_not_join_parts(link_check, final, joined):
    """Exact chain of 10 cameras (edges i-1, i-2) with one link across frames 5 and 6 (4-6 and 5-7 taken away);
    frames 6-9 turned together by 3 deg about frame 6's centre, so every edge within 0-5 and within 6-9 is exact
    and only link 5-6 is off.  Frames 5 and 6 each pool it with two exact edges and pass; in the final verdict
    (cfg.link_check: within the check's own quality_max_sampson_px, 0.5) the link joins nothing and frames 6-9 fail
    naming it; without it, or during the run, the ten frames stay one reconstruction."""
    from ctnerf_lite.config import get_config
    from ctnerf_lite.ctnerf import judge_registration

    n = 10
    edges = [(i, j) for i in range(n) for j in (i + 1, i + 2) if j < n and (i, j) not in ((4, 6), (5, 7))]
    K, c2w, pairs = _exact_chain(edges, n)
    est = c2w.copy()
    T = np.eye(4)
    T[:3, :3] = cv2_rodrigues([np.radians(3.0), 0, 0])
    T[:3, 3] = c2w[6, :3, 3] - T[:3, :3] @ c2w[6, :3, 3]  # about frame 6's centre
    est[6:] = T @ c2w[6:]
    P, Ks = torch.as_tensor(est, dtype=torch.float32), torch.as_tensor(np.repeat(K[None], n, 0), dtype=torch.float32)
    # the other checks of the final verdict off (as above), the one-scale check by the sides' scales too: with the
    # link check off it is what sees the turned part (below)
    cfg = get_config("lite", mv_check=False, link_check=link_check, verify_turn_deg=0, scale_max_ratio=0)
    assert cfg.quality_max_sampson_px == 0.5
    if final and not link_check:
        both = judge_registration(P, Ks, pairs, edges, list(range(n)), replace(cfg, scale_max_ratio=1.1))
        assert not all(r["registered"] for r in both if r["frame"] >= 6), [r["reason"] for r in both]
    recs = {r["frame"]: r for r in judge_registration(P, Ks, pairs, edges, list(range(n)), cfg, final=final)}
    assert recs[5]["edge_sampson_px"][recs[5]["edges"].index(6)] > 1.0  # the link itself is off ...
    assert max(recs[5]["edge_sampson_px"][:2]) < 1e-3 and recs[5]["sampson_px_median"] < 1e-3  # ... its frames not
    kept = [k for k in recs if recs[k]["registered"]]
    if joined:
        assert kept == list(range(n))
    else:
        assert kept == [0, 1, 2, 3, 4, 5]
        for k in (6, 7, 8, 9):
            assert "links whose own matches disagree with the poses" in recs[k]["reason"], recs[k]["reason"]
            assert "5-6 (" in recs[k]["reason"] and "[6..9] (4)" in recs[k]["reason"]


@pytest.mark.parametrize("cross_px, inside_px, kept", [
    (2.5, None, [0, 1, 2, 3, 4]),  # a second link between the parts disagrees: the lone link 4-5 joins nothing
    (1.0, None, list(range(9))),  # off by less than contest_px: it joins nothing itself, and contests nothing
    (0.3, None, list(range(9))),  # the second link agrees: two links join the parts, nothing is contested
    (None, 2.5, list(range(9))),  # a disagreeing link inside one part contests nothing
])
def test_connected_check_a_contested_lone_link_does_not_join_parts(cross_px, inside_px, kept):
    """Parts 0-4 and 5-8, each tied within by links to the next two frames, joined by the agreeing link 4-5 alone
    (79 matches at 0.27 px): when another link between the two parts (3-6) disagrees with the poses, the parts are
    placed against each other by one match set that nothing confirms, and the smaller fails, naming both links;
    with contest_px 0 (off) they stay joined."""
    from ctnerf_lite.ctnerf import connected_check, contested_links

    px = {(a, b): 0.2 for part in (range(5), range(5, 9)) for a in part for b in part if 0 < b - a <= 2}
    px[(4, 5)] = 0.27
    if cross_px is not None:
        px[(3, 6)] = cross_px
    if inside_px is not None:
        px[(5, 8)] = inside_px

    def recs():
        out = []
        for k in range(9):
            e = sorted({b if a == k else a for a, b in px if k in (a, b)})
            out.append({"frame": k, "registered": True, "edges": e,
                        "edge_matches": [79 if {k, j} == {4, 5} else 40 for j in e],
                        "edge_sampson_px": [px[(min(k, j), max(k, j))] for j in e]})
        return out

    got = {r["frame"]: r for r in connected_check(recs(), link_max_px=0.5, contest_px=2.0)}
    assert [k for k in got if got[k]["registered"]] == kept, {k: got[k].get("reason") for k in got}
    if cross_px is not None and cross_px > 2.0:
        assert "lone link that the other links between the two parts contradict (4-5 (79) against 3-6 (2.50 px))" \
            in got[7]["reason"], got[7]["reason"]
        joins = {e: None for e, v in px.items() if v <= 0.5}
        assert contested_links(range(9), joins, {(3, 6): 2.5}) == {(4, 5): [(3, 6)]}
    assert all(r["registered"] for r in connected_check(recs(), link_max_px=0.5, contest_px=0.0))


@pytest.mark.parametrize("seed", range(6))
def test_bridges_and_contested_links_equal_removing_each_link_in_turn(seed):
    """Tarjan's bridges against the definition (a link whose removal separates its ends, by union-find), on random
    graphs with repeated and reversed links and several components; contested_links, which now looks only at the
    bridges, against the same definition applied to every link."""
    from ctnerf_lite.ctnerf import _union_find, bridges, contested_links

    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 30))
    links = [(int(a), int(a) + int(rng.integers(1, 4))) for a in rng.integers(0, n - 3, int(rng.integers(3, 2 * n)))]
    links += [(b, a) for a, b in links[:2]]  # a link repeated the other way round is no bridge
    without = [_union_find(range(n), links[:k] + links[k + 1:]) for k in range(len(links))]
    ref = {e for k, e in enumerate(links) if without[k](e[0]) != without[k](e[1])}
    assert ref  # the random graphs do have bridges
    assert bridges(range(n), links) == ref
    joins = dict.fromkeys(dict.fromkeys(links))
    off = {(int(a), int(a) + int(rng.integers(2, 6))): 2.5 for a in rng.integers(0, n - 6, 4)}
    whole, want = _union_find(range(n), joins), {}
    for e in joins:
        find = _union_find(range(n), [x for x in joins if x != e])
        if find(e[0]) == find(e[1]):
            continue
        cross = [x for x in off if whole(x[0]) == whole(e[0]) == whole(x[1])
                 and {find(x[0]), find(x[1])} == {find(e[0]), find(e[1])}]
        if cross:
            want[e] = sorted(cross)
    assert contested_links(range(n), joins, off) == want
    assert contested_links(range(n), joins, {}) == {}


@pytest.mark.parametrize("matches, joined", [(30, False), (50, True)])
def test_connected_check_a_far_weak_link_does_not_join_parts(matches, joined):
    """Two chains, frames 0-5 and 10-13, tied only by one link 2-12 (ten frames apart): with fewer verified matches
    than link_min_matches (what a false match set on repetitive texture has) the parts stay apart and the smaller
    fails, naming the link; with as many it joins them.  Near links (<= 3 frames apart) join whatever their count,
    and records without per-edge counts are judged as before."""
    from ctnerf_lite.ctnerf import connected_check

    chain = {k: [k - 1, k + 1] for k in range(6)} | {k: [k - 1, k + 1] for k in range(10, 14)}
    chain[0], chain[5], chain[10], chain[13] = [1], [4], [11], [12]
    chain[2], chain[12] = chain[2] + [12], chain[12] + [2]

    def recs(counts=True):
        return [{"frame": k, "registered": True, "edges": sorted(e),
                 **({"edge_matches": [matches if abs(j - k) > 3 else 5 for j in sorted(e)]} if counts else {})}
                for k, e in chain.items()]

    out = {r["frame"]: r for r in connected_check(recs(), weak_below=50)}
    kept = [k for k in out if out[k]["registered"]]
    if joined:
        assert kept == list(chain)
    else:
        assert kept == [0, 1, 2, 3, 4, 5]
        assert "far links with few matches (< 50: 2-12 (30))" in out[12]["reason"], out[12]["reason"]
    assert all(r["registered"] for r in connected_check(recs(), weak_below=0))
    assert all(r["registered"] for r in connected_check(recs(counts=False), weak_below=50))


def test_chain_warnings_name_low_matches_no_parallax_and_jumps():
    """Exact synthetic chain: cameras stepping 0.1 along x, one step of 1.0 (a jump), one pure rotation (no
    parallax), one pair with 10 matches: each gets its warning and nothing else does."""
    from ctnerf_lite.ctnerf import chain_warnings
    from data_tools.synth import intrinsics

    rng = np.random.default_rng(3)
    K = intrinsics(96, 72, 60.0)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 8], (200, 3))
    C = [0.0, 0.1, 0.2, 0.3, 1.3, 1.4, 1.4, 1.5, 1.6]  # step 3->4 jumps; 5->6 only rotates
    c2w = np.repeat(np.eye(4)[None], len(C), 0)
    c2w[:, 0, 3] = C
    c2w[6, :3, :3] = cv2_rodrigues([0, 0.05, 0])
    pairs = {}
    for a in range(len(C) - 1):
        q, p = _project_matches(X[:10] if a == 7 else X, c2w[a], c2w[a + 1], K)
        pairs[(a, a + 1)] = tuple(torch.as_tensor(v, dtype=torch.float32) for v in (q, p, np.ones(len(q))))
    Ks = np.repeat(K[None], len(C), 0)
    w = chain_warnings(c2w, Ks, pairs, list(range(len(C))), min_matches=25, names=[f"im{k}" for k in range(9)])
    got = sorted((x["frame"], x["kind"]) for x in w)
    assert got == [(4, "pose-jump"), (6, "no-parallax"), (8, "low-matches")], w
    assert any(x["message"].startswith("im6: near-zero parallax with im5") for x in w)


def cv2_rodrigues(r):
    import cv2

    return cv2.Rodrigues(np.asarray(r, np.float64))[0]


def test_weak_link_gets_dense_matches_once(orbit96):
    """cfg.dense_below: a new frame whose link to its nearest posed frame has too few sparse matches also gets
    the dense matcher's; the sparse ones stay first (their keypoints still chain into tracks), only that pair
    changes, it happens once, and the checkpoint keeps it."""
    imgs, _, K, _ = orbit96
    images = imgs[:6]
    cfg = get_config("smoke", test_every=0, dense_below=40)
    full = _matcher(images, cfg)
    calls = []

    def sparse(i, j):  # the link 3-4 is weak: 12 matches; every other pair has all of its own
        q, p, c = full(i, j)
        return (q[:12], p[:12], c[:12]) if (i, j) == (3, 4) else (q, p, c)

    def dense(i, j):
        calls.append((i, j))
        return match(images[i], images[j], "dense", upsample_below=cfg.match_upsample_below)

    opt = make_optimiser(images, K, cfg, sparse, dense_matcher=dense)
    opt.active = [0, 1, 2, 3]
    before = {k: [t.clone() for t in opt.pair(*k)] for k in [(2, 3), (3, 4)]}
    opt.add_edges(4)
    assert calls == [(3, 4)] and opt.densified == {(3, 4): 12}
    q, p, c = opt.pair(3, 4)
    assert len(q) > 100 and torch.equal(q[:12], before[(3, 4)][0]) and torch.equal(p[:12], before[(3, 4)][1])
    assert torch.equal(opt.pair(2, 3)[0], before[(2, 3)][0])  # a strong link is left alone
    assert opt.densify(3, 4) == 0 and calls == [(3, 4)]  # once per pair
    opt.add_edges(5)  # 4-5 has all its matches (> dense_below): no dense matching
    assert calls == [(3, 4)]
    o2 = make_optimiser(images, K, cfg, sparse, dense_matcher=dense)
    o2.load_state_dict(torch.load(_roundtrip(opt.state_dict()), weights_only=False))
    assert o2.densified == {(3, 4): 12} and torch.equal(o2.pair(3, 4)[0], q)
    sp = opt.sparse_pairs()  # what the registration checks judge: the 12 sparse matches alone
    assert torch.equal(sp[(3, 4)][0], before[(3, 4)][0]) and opt.n_sparse(4, 3) == 12
    assert sp[(2, 3)] is opt.pairs[(2, 3)]
    off = make_optimiser(images, K, get_config("smoke", test_every=0), sparse, dense_matcher=dense)
    off.active = [0, 1, 2, 3]
    off.add_edges(4)
    assert calls == [(3, 4)] and not off.densified and len(off.pair(3, 4)[0]) == 12  # dense_below 0: never



def test_far_links_need_min_loop_matches_near_ones_min_edge_matches(orbit96):
    """An edge to an older keyframe (a loop edge) is used only with cfg.min_loop_matches verified matches, an edge to
    frame i-2 or i-3 with cfg.min_edge_matches, and the chain's own link to frame i-1 always: far, thinly matched
    links on repetitive texture are false sets that bend the chain (synth_repetitive), the same count the final
    verdict asks of a far link (cfg.link_min_matches).  Frame 8 after frames 0-7: its candidates are 7 (its own
    link), 6 and 5 (near) and keyframes 0 and 4 (loop); pairs 0-8, 4-8, 5-8, 6-8 and 7-8 are given 49,
    50, 20, 19 and 1 matches."""
    imgs, _, K, _ = orbit96
    images = imgs[:9]
    rng = np.random.default_rng(0)

    def edges_of_8(cfg):
        n = {(0, 8): 49, (4, 8): 50, (5, 8): 20, (6, 8): 19, (7, 8): 1}

        def matcher(i, j):
            m = n.get((i, j), 200)
            return rng.uniform(0, 96, (m, 2)), rng.uniform(0, 72, (m, 2)), np.ones(m)

        opt = make_optimiser(images, K, cfg, matcher)
        opt.active = list(range(8))
        opt.add_edges(8)
        return sorted(e for e in opt.edges if 8 in e)

    cfg = get_config("smoke", test_every=0)
    assert (cfg.edges, cfg.min_loop_matches, cfg.min_edge_matches) == ("loop", 50, 20)
    assert cfg.min_loop_matches == cfg.link_min_matches
    assert edges_of_8(cfg) == [(4, 8), (5, 8), (7, 8)]
    assert edges_of_8(get_config("smoke", test_every=0, min_loop_matches=20)) == [(0, 8), (4, 8), (5, 8), (7, 8)]


def test_video_steps_register_on_keyframes_and_resume_exactly():
    """A video-like orbit (0.5 deg steps, 19 frames at 96x72): frames join the chain as keyframes once they have
    1 deg of parallax to the last one; the frames between are registered on the keyframes on both sides, every frame
    gets a pose as close to the truth as the keyframes' (relative rotations, which need no alignment), and a run
    killed after a keyframe resumes to the same poses (the keyframes are in the checkpoint)."""
    from ctnerf_lite.ctnerf import relative_rotation_errors_deg

    imgs, _, K, c2w = make_scene("orbit", 19, (96, 72), seed=23, arc_deg=9.0)
    # 9 deg of orbit at 96x72: too little parallax for the final verdict to verify (parallax_check, tested on its
    # own); the keyframes and the frames between are what this test is about
    cfg = get_config("smoke", **TINY, test_every=0, verify_turn_deg=0)
    states = []
    full = run(imgs, K, cfg, _matcher(imgs, cfg), checkpoint_fn=lambda s: states.append(s), progress=False)
    keys = full.keyframes
    assert keys is not None and keys[0] == 0 and keys[-1] == 18 and 4 <= len(keys) <= 12, keys  # measured every 2nd
    between = [k for k in range(19) if k not in keys]
    entry = next(e for e in full.log if e["stage"] == "keyframes")
    assert entry["keyframes"] == keys
    posed = [k for k in range(19) if np.isfinite(full.c2w[k]).all()]
    assert posed == list(range(19)), posed
    rel_keys = relative_rotation_errors_deg(full.c2w[keys], c2w[keys]).mean()
    rel_all = relative_rotation_errors_deg(full.c2w, c2w).mean()
    assert rel_all < 0.5 and rel_all < 1.5 * rel_keys + 0.05, (rel_all, rel_keys)  # measured 0.081, 0.086 deg
    tracked = {e["frame"] for e in full.log if e["stage"] == "track"}
    assert set(between) <= tracked and all(r["registered"] for r in full.quality if r["frame"] in between)
    win = [e for e in full.log if e["stage"] == "window"]
    assert win and all(e["frame"] in keys for e in win)  # window BA runs at keyframes only

    class Killed(Exception):
        pass

    saved = []

    def dies_after_the_third_keyframe_after_init(state):
        saved.append(state)
        if state["done_frames"] == keys[cfg.n_init + 2] + 1:
            raise Killed

    with pytest.raises(Killed):
        run(imgs, K, cfg, _matcher(imgs, cfg), checkpoint_fn=dies_after_the_third_keyframe_after_init, progress=False)
    state = torch.load(_roundtrip(saved[-1]), weights_only=False)
    assert state["keyframes"] == keys
    resumed = run(imgs, K, cfg, _matcher(imgs, cfg), resume_state=state, progress=False)
    assert np.allclose(resumed.c2w, full.c2w, atol=1e-6) and resumed.keyframes == keys
