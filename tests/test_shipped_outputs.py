"""Every shipped scenario, the report and the design summary give the pinned bytes (on a machine
whose digests are pinned: tests/shipped_outputs.py says why the bytes are the machine's)."""

import json

import pytest

from shipped_outputs import MANIFEST, compute_digests, machine_signature


@pytest.mark.slow
def test_shipped_outputs_are_byte_identical_to_the_pinned_digests(tmp_path):
    by_machine = json.loads(MANIFEST.read_text(encoding="utf-8"))
    signature = machine_signature()
    if signature not in by_machine:
        pytest.skip(f"no digests pinned for this machine ({signature}; pinned: "
                    f"{', '.join(by_machine)}): `python tests/shipped_outputs.py --write` pins "
                    "them here, from a commit whose outputs are known good")
    pinned = by_machine[signature]
    digests = compute_digests(tmp_path)
    assert sorted(digests) == sorted(pinned), "the set of output files changed"
    changed = [name for name in pinned if digests[name] != pinned[name]]
    assert not changed, (f"{len(changed)} output file(s) changed: {changed[:8]}; if the change is "
                         "meant, regenerate with `python tests/shipped_outputs.py --write`")


def test_the_machine_signature_names_what_the_bytes_depend_on():
    signature = machine_signature()
    for part in ("openblas=", "avx512=", "numpy=", "scipy=", "onnxruntime="):
        assert part in signature
