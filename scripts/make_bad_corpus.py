"""Write tests/assets/bad/: one small file per kind of bad input svll must reject clearly.

Each data file holds three records: a good one, then (at index 1) the bad one, then a good one, so
the tests can check that the error names record 1 and that ``--on-error skip`` keeps the others.
``expected.json`` maps each file to the field its error must name (``null``: the file as a whole).

Run: python scripts/make_bad_corpus.py
"""

from __future__ import annotations

import copy
import json
import shutil
import zlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "tests" / "assets" / "er_sample"
OUT = REPO / "tests" / "assets" / "bad"


def _good_record() -> dict:
    rec = copy.deepcopy(json.loads((SAMPLE / "train.json").read_text())[0])
    for i, p in enumerate(rec["images"]):
        name = f"ok_{i}.png"
        shutil.copyfile(SAMPLE / p, OUT / "images" / name)
        rec["images"][i] = f"images/{name}"
    return rec


def _write(name: str, bad: dict | None, raw: str | None = None) -> None:
    good = _good_record()
    text = raw if raw is not None else json.dumps([good, bad, good], indent=1)
    (OUT / name).write_text(text)


def _assistant_turn(rec: dict) -> int:
    return next(k for k, m in enumerate(rec["messages"]) if m["role"] == "assistant")


def _bomb_png(path: Path, side: int = 12_000) -> None:
    # A 1-bit 12000x12000 image (144M pixels) compresses to a few KB; decoding it needs 18 MB as
    # 1-bit and 432 MB as RGB. Written by hand so making it needs no memory.
    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    row = b"\x00" + b"\x00" * (side // 8)
    comp = zlib.compressobj(9)
    body = b"".join(comp.compress(row) for _ in range(side)) + comp.flush()
    ihdr = side.to_bytes(4, "big") * 2 + bytes([1, 0, 0, 0, 0])
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b""))


def main() -> None:
    if OUT.exists():
        shutil.rmtree(OUT)
    (OUT / "images").mkdir(parents=True)
    expected: dict[str, str | None] = {}

    good = _good_record()
    full = json.dumps([good, good], indent=1)
    (OUT / "malformed.json").write_text(full.replace('"role": "user"', '"role" "user"', 1))
    expected["malformed.json"] = None
    (OUT / "truncated.json").write_text(full[: len(full) // 2])
    expected["truncated.json"] = None

    rec = _good_record()
    rec["images"][0] = "images/does_not_exist.png"
    _write("missing_image.json", rec)
    expected["missing_image.json"] = "images[0]"

    (OUT / "images" / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\rIHDR" + b"garbage" * 20)
    rec = _good_record()
    rec["images"][0] = "images/corrupt.png"
    _write("corrupt_png.json", rec)
    expected["corrupt_png.json"] = "images[0]"

    _bomb_png(OUT / "images" / "bomb.png")
    rec = _good_record()
    rec["images"][0] = "images/bomb.png"
    _write("oversized_image.json", rec)
    expected["oversized_image.json"] = "images[0]"

    rec = _good_record()
    rec["images"] = rec["images"][:-1]
    _write("image_count_mismatch.json", rec)
    k = max(i for i, m in enumerate(rec["messages"]) if m["role"] == "user" and "<image>" in m["content"])
    expected["image_count_mismatch.json"] = f"messages[{k}].content"

    rec = _good_record()
    k = _assistant_turn(rec)
    rec["messages"][k]["content"] = "I will fly. <DecisionMaking>fly to Moon</DecisionMaking>"
    # Without the echo: an echo would say what was executed, which is then the step's action whatever the text.
    echo = rec["messages"][k + 1]["content"]
    rec["messages"][k + 1]["content"] = echo.replace('After executing your previous "navigate to GarbageCan", you get this new image above.\n', "")
    assert rec["messages"][k + 1]["content"] != echo
    _write("unknown_verb.json", rec)
    expected["unknown_verb.json"] = f"messages[{k}].content"

    # The step's action is what the next turn echoes as executed, so the unknown object is in the echo.
    rec = _good_record()
    rec["messages"][k]["content"] = "<DecisionMaking>navigate to Spaceship</DecisionMaking>"
    echo = rec["messages"][k + 1]["content"]
    rec["messages"][k + 1]["content"] = echo.replace('previous "navigate to GarbageCan"', 'previous "navigate to Spaceship"')
    assert rec["messages"][k + 1]["content"] != echo
    _write("unknown_object.json", rec)
    expected["unknown_object.json"] = f"messages[{k + 1}].content"

    rec = _good_record()
    rec["messages"] = []
    rec["images"] = []
    _write("empty_conversation.json", rec)
    expected["empty_conversation.json"] = "messages"

    rec = _good_record()
    rec["messages"][k]["content"] = {"text": "navigate to Desk"}
    _write("non_string_content.json", rec)
    expected["non_string_content.json"] = f"messages[{k}].content"

    rec = _good_record()
    rec["images"][0] = "../../x.png"
    _write("path_escape.json", rec)
    expected["path_escape.json"] = "images[0]"

    # Configs: each run as `python -m svll.train <stage> --config FILE`; the error names the key.
    base = (REPO / "configs" / "tiny" / "stage1.yaml").read_text()
    (OUT / "config_typo.yaml").write_text(base.replace("learning_rate:", "lerning_rate:"))
    expected["config_typo.yaml"] = "train.lerning_rate"
    (OUT / "config_wrong_type.yaml").write_text(base.replace("batch_size: 8", "batch_size: eight"))
    expected["config_wrong_type.yaml"] = "train.batch_size"
    (OUT / "config_missing_key.yaml").write_text(base.replace("  train_file: tests/assets/er_sample/train.json\n", ""))
    expected["config_missing_key.yaml"] = "data.train_file"
    stage3 = (REPO / "configs" / "tiny" / "stage3.yaml").read_text()
    (OUT / "config_stage3_no_pairs.yaml").write_text(
        stage3.replace("tests/assets/pref_sample/pairs.jsonl", "tests/assets/bad/no_such_pairs.jsonl")
    )
    expected["config_stage3_no_pairs.yaml"] = "no_such_pairs.jsonl"
    (OUT / "config_model_missing.yaml").write_text(base.replace("runs/tiny/base", "tests/assets/bad/no_such_model"))
    expected["config_model_missing.yaml"] = "no_such_model"

    (OUT / "expected.json").write_text(json.dumps(expected, indent=1, sort_keys=True) + "\n")
    print(f"wrote {len(expected)} cases to {OUT}")


if __name__ == "__main__":
    main()
