"""dlib's face ResNet on the fast engine: the format reader, the converter, the cache, parity
with dlib (per layer against dlib's semantics in numpy, end to end against dlib itself), the
``embed.engine`` switch and its fallback, and one network batch per item."""

from __future__ import annotations

import logging
import sys

import cv2
import numpy as np
import pytest
from dlib_nets import ADD_PREV, MARKER, RELU, affine, bn_con, con, fc, pool, reference_forward, write_net

from facesynth.config import defaults
from facesynth.embed import (
    EMBED_SCHEMA,
    DlibFormatError,
    EngineUnavailable,
    FivePointAligner,
    ResNetEngine,
    converted_model,
    embedders,
    engine,
    face_chip,
    make_embedder,
    read_dlib_net,
    resolved_embed_config,
)
from facesynth.embed.dlib_format import parse_dlib_net
from facesynth.embed.dlib_resnet import FACE_RESNET, _Builder, face_resnet_onnx, match_face_resnet
from facesynth.errors import ConfigError
from facesynth.imageio import read_image

ort = pytest.importorskip("onnxruntime")
MODEL = engine.dlib_model_path()


def _cfg(**kw) -> dict:
    cfg = defaults(EMBED_SCHEMA)["embed"]
    cfg.update(kw)
    return cfg


@pytest.fixture(autouse=True)
def fresh_engines(monkeypatch, tmp_path):
    """Each test loads engines anew, converting into its own cache folder."""
    monkeypatch.setattr(embedders, "_ENGINES", {})
    monkeypatch.setenv("FACESYNTH_CACHE", str(tmp_path / "cache"))


def _session(model: bytes):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


def _lfw_chips(lfw_dir, n: int) -> np.ndarray:
    e = make_embedder(_cfg(engine="dlib"))
    paths = sorted((lfw_dir / "images").glob("*/*.jpg"))[::97][:n]
    rgbs = [cv2.cvtColor(read_image(p), cv2.COLOR_BGR2RGB) for p in paths]
    return np.stack(e.chips(rgbs, [e.finder.find(r, None, "auto")[0] for r in rgbs]))


def _dlib_descriptors(chips) -> np.ndarray:
    e = make_embedder(_cfg(engine="dlib"))
    return e.descriptors(list(chips))


def _cosines(a, b) -> np.ndarray:
    return (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)


# ------------------------------------------------------------------ reader and graph on tiny nets


TINY_SPEC = [("con", 4, 3, 2), ("affine",), ("relu",), ("tag", 1), ("con", 6, 3, 2), ("affine",), ("tag", 2),
             ("skip", 1), ("avg_pool", 2, 2), ("add_prev", 2), ("relu",), ("avg_pool", 0, 1), ("fc", 5)]


def _tiny_layers(rng, first_pad: int = 0) -> list:
    r = lambda *s: rng.normal(size=s).astype(np.float32)  # noqa: E731
    return [con(r(4, 3, 3, 3), r(4), 2 if first_pad == 0 else 1, first_pad), affine(r(4) + 2, r(4)), RELU, MARKER,
            con(r(6, 4, 3, 3), r(6), 2, 0), affine(r(6), r(6)), MARKER, MARKER, pool("avg", 2, 2), ADD_PREV, RELU,
            pool("avg", 0, 1), fc(r(6, 5))]


@pytest.mark.parametrize("first_pad", [0, 1])
def test_tiny_network_reads_back_and_runs_as_dlib_would(first_pad):
    """A 9x9 network with a downsampling block whose branches differ in channels (4 vs 6) and
    size (2x2 pooled shortcut, 1x1 strided branch): the zero-padded add, the folded affine, the
    folded (or, with padding, explicit) input normalisation, all against numpy."""
    rng = np.random.default_rng(first_pad)
    data = write_net(_tiny_layers(rng, first_pad), mean=(100.5, -3.25, 7.0), size=(9, 9))
    net = parse_dlib_net(data, "tiny")
    assert net.loss == {"type": "metric", "margin": pytest.approx(0.04), "distance_threshold": pytest.approx(0.6)}
    assert net.input["mean_rgb"] == (100.5, -3.25, 7.0) and net.input["size"] == (9, 9)
    assert [lay.kind for lay in net.layers] == [s[0] if s[0] not in ("tag", "skip") else "marker" for s in TINY_SPEC]
    rng = np.random.default_rng(first_pad)  # the same draws again: the weights read back exactly
    w0, b0 = rng.normal(size=(4, 3, 3, 3)).astype(np.float32), rng.normal(size=4).astype(np.float32)
    np.testing.assert_array_equal(net.layers[0].weights["filters"], w0)
    np.testing.assert_array_equal(net.layers[0].weights["bias"], b0)
    assert net.layers[0].params["padding"] == (first_pad, first_pad)
    model = _Builder(net).build(list(zip(TINY_SPEC, net.layers)), probes=True)
    sess = _session(model)
    chips = np.random.default_rng(5).integers(0, 256, (3, 9, 9, 3)).astype(np.uint8)
    outs = dict(zip([o.name for o in sess.get_outputs()],
                    sess.run(None, {"rgb": chips.transpose(0, 3, 1, 2).astype(np.float32)})))
    ref = reference_forward(net, TINY_SPEC, chips)
    for name, got in outs.items():
        want = ref[-1] if name == "descriptor" else ref[int(name[1:4])]
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max(), err_msg=name)
    # the larger of both branches (with a padded first layer the sizes agree, the channels not)
    assert outs["L009_add_prev"].shape == ((3, 6, 2, 2) if first_pad == 0 else (3, 6, 4, 4))


def test_batch_norm_layers_read_as_dlibs_inference_affine():
    g, b = np.float32([1.5, -2.0]), np.float32([0.25, 3.0])
    mean, var = np.float32([0.5, -1.0]), np.float32([4.0, 0.25])
    layers = _tiny_layers(np.random.default_rng(0))
    layers[1] = bn_con(np.r_[g, g], np.r_[b, b], np.r_[mean, mean], np.r_[var, var], eps=0.0625)
    lay = parse_dlib_net(write_net(layers, size=(9, 9))).layers[1]
    gamma = g / np.sqrt(var + 0.0625)
    assert lay.kind == "affine"
    np.testing.assert_allclose(lay.weights["gamma"], np.r_[gamma, gamma], rtol=1e-6)
    np.testing.assert_allclose(lay.weights["beta"], np.r_[b - gamma * mean, b - gamma * mean], rtol=1e-6)


def test_reader_refuses_files_it_does_not_understand(tmp_path):
    good = write_net(_tiny_layers(np.random.default_rng(0)), size=(9, 9))
    parse_dlib_net(good)
    cases = {
        "empty file": b"",
        "file ends inside a value": good[:-7],
        "unread bytes": good + b"\x00",
        "unsupported loss layer 'loss_multiclass_log_'": write_net(_tiny_layers(np.random.default_rng(0)),
                                                                   loss="loss_multiclass_log_"),
        "unsupported layer type 'prelu_'": good.replace(b"\x05relu_", b"\x06prelu_", 1),
        "version": b"\x01\x07" + good[2:],
        "bad integer control byte": b"\x01\x01\x7f",
    }
    for why, data in cases.items():
        with pytest.raises(DlibFormatError, match=why) as e:
            parse_dlib_net(data, "bad.dat")
        assert "bad.dat" in str(e.value) and "not a dlib DNN file this converter understands" in str(e.value)
    with pytest.raises(DlibFormatError, match="not the dlib_face_recognition_resnet_model_v1 layout"):
        face_resnet_onnx(parse_dlib_net(good), "tiny.dat")
    trunc = tmp_path / "truncated.dat"
    trunc.write_bytes(MODEL.read_bytes()[:100_000])
    with pytest.raises(DlibFormatError, match="file ends"):
        read_dlib_net(trunc)
    with pytest.raises(EngineUnavailable, match="cannot convert dlib's ResNet:.*truncated.dat"):
        ResNetEngine(source=trunc, cache=tmp_path / "c")


# ------------------------------------------------------------------ the real model file


def test_real_model_layout_and_per_layer_parity(lfw_dir):
    """The real file: every byte read, the layout matched, then every layer's output of the ONNX
    graph against dlib's semantics in numpy on two real chips, and the descriptor against dlib."""
    net = read_dlib_net(MODEL)
    assert len(net.layers) == len(FACE_RESNET) == 130 and sum(lay.kind == "marker" for lay in net.layers) == 22
    assert sum(a.size for lay in net.layers for a in lay.weights.values() if a is not None) == 5_614_592
    assert net.input["mean_rgb"] == pytest.approx((122.782, 117.001, 104.298)) and net.input["size"] == (150, 150)
    assert len(match_face_resnet(net)) == 130
    chips = _lfw_chips(lfw_dir, 2)
    sess = _session(face_resnet_onnx(net, probes=True))
    names = [o.name for o in sess.get_outputs()]
    outs = dict(zip(names, sess.run(None, {"rgb": chips.transpose(0, 3, 1, 2).astype(np.float32)})))
    ref = reference_forward(net, FACE_RESNET, chips)
    assert len(outs) == 1 + 108 - 30  # descriptor + every layer but the 29 folded convolutions and the fc
    for name in names[1:]:
        want = ref[int(name[1:4])]
        err = np.abs(outs[name] - want).max() / np.abs(want).max()
        assert err < 1e-4, (name, err)
    np.testing.assert_allclose(outs["descriptor"], ref[-1], atol=2e-5)
    dl = _dlib_descriptors(chips)
    np.testing.assert_allclose(outs["descriptor"], dl, atol=2e-5)
    assert outs["L099_add_prev"].shape == (2, 256, 4, 4)  # level-1 downsampling: 3x3 branch padded to 4x4


@pytest.mark.parametrize("backend", ["onnxruntime", "opencv"])
def test_engine_descriptors_equal_dlibs_on_real_chips(lfw_dir, backend):
    chips = _lfw_chips(lfw_dir, 12)
    eng = ResNetEngine(backend)
    assert eng.backend == backend
    got = eng.embed_chips(chips)
    want = _dlib_descriptors(chips)
    assert got.shape == (12, 128) and got.dtype == np.float32
    assert _cosines(got, want).min() > 0.99999
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(eng.embed_chips(chips[3:4]), got[3:4], atol=1e-6)  # batch-independent
    with pytest.raises(ValueError, match="150, 150, 3"):
        eng.embed_chips(chips[:, :100])


def test_converted_model_cache_is_checked_and_rebuilt(tmp_path, monkeypatch):
    cache = tmp_path / "conv"
    path, record = converted_model(MODEL, cache)
    assert record["source_sha256"] == engine._sha256(MODEL) and path.name.startswith(MODEL.stem)
    assert record["onnx_sha256"] == engine._sha256(path)
    stamp = path.stat().st_mtime_ns
    assert converted_model(MODEL, cache)[0].stat().st_mtime_ns == stamp  # valid: reused
    rec = path.with_suffix(".json")
    rec.write_text(rec.read_text().replace(record["source_sha256"], "0" * 64))
    assert converted_model(MODEL, cache)[1] == record  # record of another source: rebuilt
    assert path.stat().st_mtime_ns != stamp
    path.write_bytes(path.read_bytes()[:1000])  # truncated model: rebuilt
    assert converted_model(MODEL, cache)[1] == record and engine._sha256(path) == record["onnx_sha256"]
    assert record["converter"] == engine.converter_version() and len(record["converter"]) == 16
    monkeypatch.setattr(engine, "converter_version", lambda: "another")
    assert converted_model(MODEL, cache)[1]["converter"] == "another"  # a changed converter: rebuilt
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    eng = ResNetEngine("opencv", cache=blocker / "cache")  # cache folder cannot be made: in memory
    assert "converted in memory, not cached" in eng.versions()["engine_cache"]
    assert eng.versions()["engine_model_sha256"] == record["onnx_sha256"]  # the same graph
    assert eng.embed_chips(np.zeros((1, 150, 150, 3), np.uint8)).shape == (1, 128)


# ------------------------------------------------------------------ the embed.engine switch


def test_auto_falls_back_to_dlib_with_a_logged_reason(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails
    e = make_embedder(_cfg())
    assert e.engine_name == "opencv"  # auto: the next runtime
    monkeypatch.setattr(embedders, "_ENGINES", {})

    def broken(*a, **k):
        raise cv2.error("no DNN here")
    monkeypatch.setattr(cv2.dnn, "readNetFromONNX", broken)
    with caplog.at_level(logging.WARNING, logger="facesynth.embed.embedders"):
        e = make_embedder(_cfg())
    assert e.engine is None and e.engine_name == "dlib"
    v = e.versions()
    assert v["engine"] == "dlib" and "onnxruntime: ModuleNotFoundError" in v["engine_note"]
    assert "opencv: error: no DNN here" in v["engine_note"]
    assert "fast engine unavailable, using dlib" in caplog.text
    assert e.descriptors(np.zeros((1, 150, 150, 3), np.uint8)).shape == (1, 128)  # dlib runs
    with pytest.raises(ConfigError, match="embed.engine onnxruntime: cannot load"):
        make_embedder(_cfg(engine="onnxruntime"))
    assert resolved_embed_config(_cfg())["engine"] == "dlib"


def test_jitters_and_explicit_engines(monkeypatch):
    e = make_embedder(_cfg(jitters=2))
    assert e.engine is None and "jitters" in e.versions()["engine_note"]
    with pytest.raises(ConfigError, match="jitters run on dlib only"):
        make_embedder(_cfg(jitters=2, engine="opencv"))
    assert make_embedder(_cfg(engine="dlib")).versions()["engine"] == "dlib"
    v = make_embedder(_cfg(engine="opencv")).versions()
    assert v["engine"] == "opencv" and len(v["engine_model_sha256"]) == 64


def test_cache_key_and_versions_name_the_engine(tmp_path):
    from facesynth.features import cache_folder, embedder_versions
    from facesynth.manifest import Item

    items = [Item(key="a/a_1", path=tmp_path / "a.jpg", subject="a")]
    auto, dl = _cfg(), _cfg(engine="dlib")
    assert resolved_embed_config(auto)["engine"] == "onnxruntime" and resolved_embed_config(dl) == dl
    keys = {cache_folder(tmp_path, resolved_embed_config(c), items, []) for c in (auto, dl, _cfg(engine="opencv"))}
    assert len(keys) == 3
    assert cache_folder(tmp_path, resolved_embed_config(auto), items, []) == \
        cache_folder(tmp_path, resolved_embed_config(_cfg(engine="onnxruntime")), items, [])
    assert embedder_versions(auto)["engine"] == "onnxruntime" and embedder_versions(dl)["engine"] == "dlib"
    assert resolved_embed_config(_cfg(embedder="onnx")) == _cfg(embedder="onnx")


# ------------------------------------------------------------------ batching and alignment


def test_feature_stage_embeds_every_view_of_an_item_in_one_batch(lfw_dir, tmp_path, monkeypatch):
    from facesynth.features import FeatureStage
    from facesynth.manifest import Item

    src = sorted((lfw_dir / "images").glob("*/*.jpg"))[:4]
    rdir = tmp_path / "renders"
    rdir.mkdir()
    rows = ["key,view,path"]
    for i, view in enumerate(["aligned", "s00_y40_p00", "s00_y75_p00"]):
        img = cv2.resize(read_image(src[i + 1]), (224, 224))
        cv2.imwrite(str(rdir / f"{view}.png"), img)
        rows.append(f"k,{view},{view}.png")
    (rdir / "index-00000.csv").write_text("\n".join(rows) + "\n")
    stage = FeatureStage({"embed": resolved_embed_config(_cfg()), "real": True, "render_dirs": [str(rdir)],
                          "render_views": ["all"]})
    stage.setup_worker()
    batches = []
    run = stage._embedder.engine.embed_chips
    monkeypatch.setattr(stage._embedder.engine, "embed_chips", lambda c: batches.append(len(c)) or run(c))
    res = stage.process(Item(key="k", path=src[0], subject="k"))
    assert batches == [8]  # real + 3 renders, each with its mirror image: one network pass
    X = np.frombuffer(res.blobs["features"], np.float32).reshape(4, 128)
    assert res.record["views"] == ["real", "aligned", "s00_y40_p00", "s00_y75_p00"]
    e = stage._embedder
    alone = e.embed([read_image(rdir / "s00_y40_p00.png")], None, "auto", 0.49)[0]
    np.testing.assert_allclose(X[2], alone[0], atol=1e-5)  # the same as embedding the view alone


def test_face_chip_from_given_points(lfw_dir):
    rgb = cv2.cvtColor(read_image(lfw_dir / "images" / "Abdullah_Gul" / "Abdullah_Gul_0013.jpg"), cv2.COLOR_BGR2RGB)
    al = FivePointAligner()
    box = (77.0, 77.0, 105.0, 105.0)
    pts = al.points(rgb, box)
    np.testing.assert_array_equal(face_chip(rgb, pts, box=box), al.chips([rgb], [box])[0])
    np.testing.assert_array_equal(face_chip(rgb, pts), al.chips([rgb], [box])[0])  # the box plays no part
    import dlib
    import face_recognition_models as frm

    sp68 = dlib.shape_predictor(frm.pose_predictor_model_location())
    s = sp68(rgb, dlib.rectangle(77, 77, 181, 181))
    p68 = np.array([[s.part(i).x, s.part(i).y] for i in range(68)])
    np.testing.assert_array_equal(face_chip(rgb, p68), dlib.get_face_chip(rgb, s, size=150, padding=0.25))
    with pytest.raises(ValueError, match="5 or 68"):
        face_chip(rgb, pts[:4])
