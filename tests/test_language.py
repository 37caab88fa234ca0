"""Instruction embeddings from the bundled all-MiniLM-L6-v2 (loads the model: a few seconds)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from foam.policy import language
from foam.policy.language import EMBEDDING_DIM, InstructionTable, embed_instruction, embed_instructions

PICK_RIGHT = "Pick the right yellow block"
TRANSFER_RIGHT = "Transfer the right yellow block to the left arm"


def test_importing_the_module_does_not_load_sentence_transformers() -> None:
    script = "import sys, foam.policy.language; print('sentence_transformers' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def test_embedding_is_384_d_unit_norm_and_distinguishes_instructions() -> None:
    pick, transfer = embed_instructions([PICK_RIGHT, TRANSFER_RIGHT])
    for vector in (pick, transfer):
        assert vector.shape == (EMBEDDING_DIM,) and vector.dtype == np.float32
        assert np.linalg.norm(vector) == pytest.approx(1.0, abs=1e-5)
    # The designed ambiguity: look-alike goal images, so only the instruction separates these.
    assert not np.allclose(pick, transfer, atol=1e-3)
    assert float(pick @ transfer) < 0.99
    # Similar meaning lands closer than different meaning.
    assert float(pick @ embed_instruction("Pick the left yellow block")) > float(
        pick @ embed_instruction("Open the cabinet top drawer")
    )


def test_each_string_is_encoded_once(monkeypatch: pytest.MonkeyPatch) -> None:
    first = embed_instruction(PICK_RIGHT)

    def no_model():
        raise AssertionError("the model was asked again for a cached instruction")

    monkeypatch.setattr(language, "_load_model", no_model)
    np.testing.assert_array_equal(embed_instruction(PICK_RIGHT), first)


def test_table_round_trip_and_unseen_instructions(tmp_path: Path) -> None:
    table = InstructionTable.build([PICK_RIGHT, TRANSFER_RIGHT, PICK_RIGHT])
    assert table.instructions == sorted([PICK_RIGHT, TRANSFER_RIGHT]) and len(table) == 2
    back = InstructionTable.load(table.save(tmp_path / "instructions.safetensors"))
    assert back.instructions == table.instructions and back.model == language.MODEL_NAME
    np.testing.assert_array_equal(back.stack(table.instructions), table.stack(table.instructions))
    unseen = "Pick the right purple block"
    assert unseen not in back
    np.testing.assert_allclose(back[unseen], embed_instruction(unseen))
    assert unseen in back


def test_table_refuses_wrong_sized_embeddings() -> None:
    with pytest.raises(ValueError, match="expected \\(384,\\)"):
        InstructionTable({"x": np.zeros(10)})
