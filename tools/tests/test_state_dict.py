"""Module paths produce exactly the original state_dict keys (bev-encoder.md App. A, ssr-head.md §7)."""
import os
import re

import pytest
import torch

from conftest import require_spec
from reference.model import SSR
import convert_checkpoint


@pytest.fixture(scope="module")
def full_sd():
    return SSR().state_dict()


def test_key_counts(full_sd):
    assert len(full_sd) == 583
    nbt = [k for k in full_sd if k.endswith("num_batches_tracked")]
    assert len(nbt) == 53 and all(full_sd[k].dtype == torch.int64 and full_sd[k].shape == () for k in nbt)
    assert sum(convert_checkpoint.is_unused(k) for k in full_sd) == 64
    wm = [k for k in full_sd if k.startswith(("latent_world_model.", "tokenfuser.", "pts_bbox_head.action_mln."))]
    assert len(wm) == 42


def test_missing_spec_is_a_failure_never_a_skip(monkeypatch, tmp_path):
    """The spec checks read docs/spec; without it they fail (naming the missing files), never skip."""
    import conftest
    assert conftest.require_spec() == conftest.SPEC_DIR
    monkeypatch.setattr(conftest, "SPEC_DIR", str(tmp_path))
    with pytest.raises(pytest.fail.Exception, match="bev-encoder.md, ssr-head.md, io.md"):
        conftest.require_spec()


def test_appendix_a_keys_and_shapes(full_sd):
    d = require_spec()
    txt = open(os.path.join(d, "bev-encoder.md")).read()
    app = txt[txt.index("## Appendix A"):]
    want = {}
    for line in app.splitlines():
        m = re.match(r"^(\S+)  \[(.*)\]$", line)
        if m:
            want[m.group(1)] = [int(x) for x in m.group(2).split(",") if x.strip()]
    assert len(want) == 415
    for k, s in want.items():
        assert k in full_sd, k
        assert list(full_sd[k].shape) == s, k


def test_head_spec_table_keys_present(full_sd):
    """Every literal key named in ssr-head.md §7 exists (with its shape where the row gives one)."""
    d = require_spec()
    txt = open(os.path.join(d, "ssr-head.md")).read()
    sec = txt[txt.index("## 7. State dict"):txt.index("## 8. Reference inference")]
    n = 0
    for line in sec.splitlines():
        m = re.match(r"^\| `([a-z_][\w.]+)` \| \[([\d, ]+)\] \|", line)
        if m and "{" not in m.group(1) and "<" not in m.group(1):
            k = m.group(1)
            if k.startswith(("attentions.", "ffns.", "norms.")):
                continue  # per-layer suffix table
            assert k in full_sd, k
            assert list(full_sd[k].shape) == [int(x) for x in m.group(2).split(",")], k
            n += 1
    assert n > 40


def test_reference_loads_its_own_checkpoint_strictly(tmp_path, full_sd):
    src = SSR()
    with torch.no_grad():
        for p in src.parameters():
            p.add_(0.01)  # differ from a fresh init
    path = tmp_path / "ckpt.pth"
    torch.save({"state_dict": src.state_dict(), "meta": {"note": "test"}}, path)
    sd = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
    dst = SSR()
    res = dst.load_state_dict(sd, strict=True)
    assert not res.missing_keys and not res.unexpected_keys
    for k, v in src.state_dict().items():
        assert torch.equal(dst.state_dict()[k], v), k
    bad = dict(sd)
    bad.pop("pts_bbox_head.code_weights")
    with pytest.raises(RuntimeError, match="code_weights"):
        SSR().load_state_dict(bad, strict=True)
