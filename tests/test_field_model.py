"""CollisionField: shapes, encoding properties, save/load, activation derivatives."""

import copy

import numpy as np
import pytest
import torch

import field
from field import synthetic as syn
from field.activations import ACTIVATIONS

torch.set_num_threads(1)


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(0, 100, n), rng.uniform(0, 100, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(0, 20, n)]
    )


def _f64(model):
    return copy.deepcopy(model).to(torch.float64)


@pytest.mark.parametrize("k", [1, 7, 256])
def test_forward_shape(k):
    model = field.CollisionField(bounds=syn.BOUNDS, t_range=syn.T_RANGE)
    out = model(torch.from_numpy(_poses(k)))
    assert out.shape == (k,)


def test_paper_default_architecture():
    model = field.CollisionField()
    assert [lin.out_features for lin in model.layers] == [128, 128, 128]
    assert model.config["activation"] == "relu"


@pytest.mark.parametrize("shape", [(5, 3), (4,), (2, 5)])
def test_bad_pose_shape_raises(shape):
    with pytest.raises(ValueError, match="shape"):
        field.CollisionField()(torch.zeros(shape))


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="unknown activation"):
        field.CollisionField(activation="gelu6")
    with pytest.raises(ValueError, match="bounds"):
        field.CollisionField(bounds=(0, 0, 0, 10))
    with pytest.raises(ValueError, match="t_range"):
        field.CollisionField(t_range=(5.0, 5.0))


def test_same_seed_same_weights_other_seed_differs():
    p = torch.from_numpy(_poses(20))
    a = field.CollisionField(seed=3, fourier_features=4)(p)
    b = field.CollisionField(seed=3, fourier_features=4)(p)
    c = field.CollisionField(seed=4, fourier_features=4)(p)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_save_load_round_trip(tmp_path):
    model = field.CollisionField(activation="softplus", fourier_features=8, bounds=(-10, 0, 50, 40), seed=5)
    with torch.no_grad():
        model.out.bias.add_(0.3)  # make sure trained (non-initial) parameters are what is restored
    path = tmp_path / "f.pt"
    field.save_field(model, path)
    loaded = field.load_field(path)
    p = torch.from_numpy(_poses(50))
    assert torch.equal(model(p), loaded(p))
    assert loaded.config == model.config


def test_load_rejects_other_files(tmp_path):
    path = tmp_path / "x.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="save_field"):
        field.load_field(path)


@pytest.mark.parametrize("fourier", [0, 8])
def test_theta_is_periodic(fourier):
    model = _f64(field.CollisionField(fourier_features=fourier, theta_harmonics=6))
    p = torch.from_numpy(_poses(100))
    q = p.clone()
    q[:, 2] += 2 * np.pi
    r = p.clone()
    r[:, 2] -= 6 * np.pi
    np.testing.assert_allclose(model(p).detach(), model(q).detach(), atol=1e-12)
    np.testing.assert_allclose(model(p).detach(), model(r).detach(), atol=1e-12)


def test_static_field_ignores_t_dynamic_does_not():
    p = torch.from_numpy(_poses(100))
    q = p.clone()
    q[:, 3] = torch.linspace(-100, 100, 100, dtype=q.dtype)
    static = field.CollisionField(dynamic=False)
    assert torch.equal(static(p), static(q))
    dynamic = field.CollisionField(dynamic=True)
    assert not torch.allclose(dynamic(p), dynamic(q))


@pytest.mark.parametrize("name", sorted(ACTIVATIONS))
def test_activation_derivatives_match_autograd(name):
    act = ACTIVATIONS[name]
    a = torch.linspace(-30, 30, 2001, dtype=torch.float64, requires_grad=True)
    y = act.torch_fn(a)
    (d1,) = torch.autograd.grad(y.sum(), a, create_graph=True)
    (d2,) = torch.autograd.grad(d1.sum(), a)
    v, n1, n2 = act.derivs(a.detach().numpy())
    np.testing.assert_allclose(v, y.detach().numpy(), atol=1e-8)
    np.testing.assert_allclose(n1, d1.detach().numpy(), atol=1e-8)
    np.testing.assert_allclose(n2, d2.numpy(), atol=1e-8)
    v0, none1, none2 = act.derivs(a.detach().numpy(), 0)
    np.testing.assert_array_equal(v0, v)
    assert none1 is None and none2 is None


@pytest.mark.parametrize("beta", [1.0, 5.0, 1.2345678901])
def test_activations_and_a_softplus_network_pickle(beta):
    import pickle

    from field.activations import smoothed, softplus_activation

    a = np.linspace(-3, 3, 13)
    for act in (softplus_activation(beta), smoothed(ACTIVATIONS["relu"], beta), *ACTIVATIONS.values()):
        again = pickle.loads(pickle.dumps(act))
        assert again.name == act.name
        np.testing.assert_array_equal(again.derivs(a)[1], act.derivs(a)[1])
    net = field.CollisionField(activation="softplus")
    p = torch.rand(5, 4)
    assert torch.equal(pickle.loads(pickle.dumps(net))(p), net(p))


def test_set_torch_threads():
    before = torch.get_num_threads()
    field.set_torch_threads(1)
    assert torch.get_num_threads() == 1
    with pytest.raises(ValueError):
        field.set_torch_threads(0)
    torch.set_num_threads(before)
