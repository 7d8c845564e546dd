"""Layout and contract rules that keep the codebase honest."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from pipeline import codec, config, registry
from pipeline.errors import PipelineError
from pipeline.stage import Port
from schemas import ALL_SCHEMAS, StageTiming, VoOdometry

REPO = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
            if node.module == "pipeline":
                names.update(f"pipeline.{a.name}" for a in node.names)
            elif node.module.startswith("pipeline."):
                names.add(node.module)
    return names


def _python_files() -> list[Path]:
    skip = {".venv", "venv", ".git", "build"}
    return [p for p in REPO.rglob("*.py") if not skip & set(p.relative_to(REPO).parts)]


def test_rerun_only_in_viz() -> None:
    offenders = [str(p.relative_to(REPO)) for p in _python_files()
                 if "rerun" in _imports(p) and p.relative_to(REPO).parts[:2] != ("pipeline", "viz")]
    assert offenders == []


def test_stage_maths_is_free_of_io_cli_and_viz() -> None:
    banned = {"click", "rerun", "mcap", "mcap_protobuf", "pipeline.recording", "pipeline.runner", "pipeline.cli",
              "pipeline.ingest", "torch"}
    # The only files stage code opens: weights (the stage contract's setup loads them) and, to cap
    # OpenBLAS threads, the process's own memory map.
    may_open = {"cellnet.py": "weights", "cann.py": "/proc/self/maps"}
    for path in (REPO / "stages").glob("*.py"):
        assert not banned & _imports(path), path.name
        text = path.read_text()
        if path.name not in may_open:
            assert "open(" not in text and "read_bytes" not in text, path.name


def test_no_pickle_in_runtime() -> None:
    for pkg in ("pipeline", "stages", "schemas"):
        for path in (REPO / pkg).rglob("*.py"):
            text = path.read_text()
            assert "import pickle" not in text and "allow_pickle=True" not in text, path


def test_proto_files_match_the_dataclasses() -> None:
    """schemas/proto/*.proto are the readable form of our own messages; regenerate with
    `python -m schemas.write_proto` when a dataclass changes."""
    own = [cls for cls in ALL_SCHEMAS if cls.PROTO_NAME.startswith("pipeline.")]
    assert own
    for cls in own:
        path = REPO / "schemas" / "proto" / (cls.PROTO_NAME.split(".")[1] + ".proto")
        assert path.read_text() == codec.proto_text(cls), f"{path} is stale"


def test_codec_roundtrip_and_determinism() -> None:
    msg = VoOdometry(frame=7, timestamp=-1_500_000_001, trans_v=0.1 + 0.2, yaw_rot_v_rad=-1e-300, mode=2,
                     yaw_offset_px=-13, trans_accepted=False)
    data = codec.encode(msg)
    assert codec.encode(msg) == data
    sdef = codec.schema_for(VoOdometry)
    back = codec.from_proto(VoOdometry, codec.decoder_for(sdef.name, sdef.encoding, sdef.data)(data))
    assert back == msg
    with pytest.raises(codec.CodecError, match="corrupt pipeline.VoOdometry"):
        codec.decoder_for(sdef.name, sdef.encoding, sdef.data)(b"\xff\xff\xff")


def test_params_canonical_json_and_strict_keys() -> None:
    from stages.vo import VoStage

    p = config.build_params(VoStage.Params, "vo", {"fov_deg": "81", "key_points": "3750,4700,8193,9210"})
    assert p.fov_deg == 81.0 and p.key_points == (3750, 4700, 8193, 9210)
    text = config.canonical_json(p)
    assert config.params_from_json(VoStage.Params, "vo", text) == p
    assert config.params_hash(p) == config.params_hash(config.params_from_json(VoStage.Params, "vo", text))
    with pytest.raises(config.ConfigError, match="recorded parameters bogus are unknown"):
        config.params_from_json(VoStage.Params, "vo", '{"bogus": 1}')
    with pytest.raises(config.ConfigError, match="stage vo: "):
        config.build_params(VoStage.Params, "vo", {"fov_deg": -5})


def test_presets_resolve() -> None:
    names = config.preset_names()
    assert {"kitti", "tum", "neuroslam-qut"} <= set(names)
    qut = config.load_preset("neuroslam-qut")
    assert qut["vo"]["key_points"] == [3750, 4700, 8193, 9210]


def test_registry_orders_and_rejects_unlagged_cycles() -> None:
    class A:
        name = "a"
        inputs = (Port("/b/out", StageTiming, lag=1),)
        outputs = (Port("/a/out", StageTiming),)

    class B:
        name = "b"
        inputs = (Port("/a/out", StageTiming),)
        outputs = (Port("/b/out", StageTiming),)

    assert [c.name for c in registry.order([B, A])] == ["a", "b"]

    class C:
        name = "c"
        inputs = (Port("/b/out", StageTiming),)
        outputs = (Port("/a/out", StageTiming),)

    with pytest.raises(PipelineError, match="cycle without a lagged port"):
        registry.order([B, C])
    assert "vo" in registry.available()
