"""Standard 3DGS PLY layout: exact round trip, header names and order, SH rest ordering, bad input."""
import numpy as np
import pytest
import torch

from stages.common import InputError
from stages.gaussians.model import GaussianModel
from stages.gaussians.ply import ply_property_names, read_ply, write_ply


def random_model(n: int, degree: int) -> GaussianModel:
    g = torch.Generator().manual_seed(degree)
    k = (degree + 1) ** 2
    return GaussianModel(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.randn(n, 3, generator=g),
        opacity_logits=torch.randn(n, generator=g),
        sh0=torch.randn(n, 1, 3, generator=g),
        shN=torch.randn(n, k - 1, 3, generator=g),
    )


def header_lines(path) -> list[str]:
    data = path.read_bytes()
    return data[: data.index(b"end_header\n") + len(b"end_header")].decode("ascii").split("\n")


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_round_trip_is_exact(tmp_path, degree):
    model = random_model(17, degree)
    path = write_ply(tmp_path / "g.ply", model)
    back = read_ply(path)
    assert back.max_sh_degree == degree and len(back) == 17
    for name, value in model.params.items():
        assert torch.equal(back.params[name], value.detach()), name


def test_header_is_the_standard_layout(tmp_path):
    path = write_ply(tmp_path / "g.ply", random_model(5, 3))
    lines = header_lines(path)
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 5"]
    assert lines[-1] == "end_header"
    names = [ln.split()[2] for ln in lines[3:-1]]
    assert all(ln.split()[:2] == ["property", "float"] for ln in lines[3:-1])
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    expected += [f"f_rest_{i}" for i in range(45)] + ["opacity", "scale_0", "scale_1", "scale_2"]
    expected += ["rot_0", "rot_1", "rot_2", "rot_3"]
    assert names == expected == ply_property_names(3)
    assert path.stat().st_size == len("\n".join(lines)) + 1 + 5 * 62 * 4


def test_values_are_stored_as_graphdeco_does(tmp_path):
    """Raw (pre-activation) values, SH rest channel-major: f_rest_j = shN[:, j % 15, j // 15]."""
    model = random_model(4, 3)
    path = write_ply(tmp_path / "g.ply", model)
    raw = path.read_bytes()
    table = np.frombuffer(raw[raw.index(b"end_header\n") + 11 :], dtype="<f4").reshape(4, 62)
    p = {k: v.detach().numpy() for k, v in model.params.items()}
    np.testing.assert_array_equal(table[:, 0:3], p["means"])
    np.testing.assert_array_equal(table[:, 3:6], 0)
    np.testing.assert_array_equal(table[:, 6:9], p["sh0"][:, 0])
    for j in range(45):
        np.testing.assert_array_equal(table[:, 9 + j], p["shN"][:, j % 15, j // 15])
    np.testing.assert_array_equal(table[:, 54], p["opacity_logits"])
    np.testing.assert_array_equal(table[:, 55:58], p["log_scales"])
    np.testing.assert_array_equal(table[:, 58:62], p["quats"])


def test_activations(tmp_path):
    model = random_model(8, 1)
    torch.testing.assert_close(model.scales, torch.exp(model.params["log_scales"]))
    torch.testing.assert_close(model.opacities, torch.sigmoid(model.params["opacity_logits"]))
    torch.testing.assert_close(model.quats.norm(dim=-1), torch.ones(8))
    assert model.sh.shape == (8, 4, 3)


def test_bad_input(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_ply(tmp_path / "missing.ply")
    bad = tmp_path / "ascii.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    with pytest.raises(InputError, match="binary_little_endian"):
        read_ply(bad)
    path = write_ply(tmp_path / "g.ply", random_model(3, 0))
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(InputError, match="truncated"):
        read_ply(path)
