"""The pipeline's one declaration (afm_core/pipeline.py): every input is some stage's
output, each node implements its stage's ports, and what starts the stages reads it."""

from __future__ import annotations

import argparse
import dataclasses

from afm_core import keys, pipeline
from afm_core import messages as m
from afm_core.features.node import FeaturizerNode
from afm_core.inference import InferenceNode
from services import up


def test_every_input_is_some_stages_output_and_the_keys_agree() -> None:
    assert pipeline.problems() == []
    assert pipeline.producer(keys.WINDOWS) is pipeline.FEATURIZER
    assert pipeline.producer(keys.RAW) is pipeline.FPGA_SIM
    assert [s.name for s in pipeline.STAGES if s.hub] == ["fpga_sim"]


def test_what_the_emulator_emits_is_what_its_stage_declares(small_table) -> None:
    from afm_core.sim.fpga import AdcConfig, FpgaEmulator

    plan, table = small_table
    emu = FpgaEmulator(table, AdcConfig(chunk_samples=65536), plan, "sim0", "r1")
    declared = {p.name: p.message for p in pipeline.FPGA_SIM.outputs}
    out = [f for _ in range(6) for f in emu.frames(1000)]
    assert out and all(isinstance(msg, declared[name]) for name, msg, _ in out)


def test_a_broken_declaration_is_said_in_words() -> None:
    orphan = dataclasses.replace(pipeline.INFERENCE, inputs=(pipeline.PERIODS,))
    twice = dataclasses.replace(pipeline.FEATURIZER, name="featurizer2")
    wrong = pipeline.Stage("x", "x", "x", (), (pipeline.Port(keys.MODES, m.Alert),))
    assert pipeline.problems((pipeline.FPGA_SIM, orphan)) == [
        "inference reads periods, which no stage writes"
    ]
    got = pipeline.problems((pipeline.FPGA_SIM, pipeline.FEATURIZER, twice, wrong))
    assert "periods is written by featurizer, featurizer2" in got
    assert "x: modes carries afm.Alert, keys says afm.Modes" in got


def test_each_node_implements_its_stage() -> None:
    from afm_core.features.node import FeaturizerConfig
    from afm_core.inference import InferenceConfig
    from afm_core.sim.fpga import FpgaEmulator

    assert (
        pipeline.FEATURIZER,
        FeaturizerConfig,
    ) == (FeaturizerNode.STAGE, FeaturizerNode.CONFIG)
    assert (pipeline.INFERENCE, InferenceConfig) == (InferenceNode.STAGE, InferenceNode.CONFIG)
    assert FpgaEmulator.STAGE is pipeline.FPGA_SIM
    node = FeaturizerNode()
    assert set(node._seq_out) == {p.name for p in pipeline.FEATURIZER.outputs}


def test_what_the_featurizer_emits_is_what_its_stage_declares(small_table) -> None:
    from tests.conftest import raw_payloads

    plan, table = small_table
    node = FeaturizerNode()
    out = []
    for _, _, payload in raw_payloads(table, plan, n_chunks=8):
        out += node.process(keys.RAW, payload, 1000)
    declared = {p.name: p.message for p in pipeline.FEATURIZER.outputs}
    assert out and all(isinstance(msg, declared[name]) for name, msg, _ in out)
    assert {name for name, _, _ in out} == set(declared)
    # a run/start is taken as the announcement of a run: no output, nothing refused
    start = m.RunStart.make(
        instrument="sim0",
        run_id="r2",
        seq=0,
        t_ns=1,
        software_version="1",
        sample_rate_hz=25e6,
        chunk_samples=65536,
        config={},
    )
    assert node.process(keys.RUN_START, m.encode(start), 2000) == []
    assert node.counters["rejected_run_start"] == 0


def test_afm_up_starts_the_stages_of_the_pipeline() -> None:
    args = up.build_parser().parse_args(["--record", "rec", "--foxglove", "--no-inference"])
    kids = up.children(args)
    assert [k.name for k in kids] == ["recorder", "fpga_sim", "featurizer", "foxglove"]
    for kid in kids:
        stage = pipeline.BY_NAME[kid.name]
        assert kid.argv[1:3] == ["-m", stage.module]
        assert kid.argv[3] == ("-l" if stage.hub else "-e")
    # the source waits for the chain's consumers and the recorder, never for the viewer
    (fpga,) = [k for k in kids if k.name == "fpga_sim"]
    waits = [fpga.argv[i + 1] for i, a in enumerate(fpga.argv) if a == "--wait-for"]
    assert waits == ["recorder", "featurizer"]
    assert isinstance(args, argparse.Namespace)
