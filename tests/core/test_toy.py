import math

import pytest
import torch
from diffusers import DDIMScheduler

from cdgs_gen.toy import GaussianMixtureDenoiser, ToyChain, abar_at_timestep


def _log_density(x, means, stds, weights, abar):
    mu = means * math.sqrt(abar)
    var = stds**2 * abar + 1 - abar
    comp = torch.distributions.Normal(mu, var.sqrt()).log_prob(x[:, None, :]).sum(-1) + weights.log()
    return torch.logsumexp(comp, dim=1)


@pytest.mark.parametrize("abar", [0.999, 0.6, 0.05])
def test_mixture_eps_is_the_exact_noisy_score(abar):
    means = torch.tensor([[0.5, -1.0], [-0.7, 0.2], [1.5, 1.5]], dtype=torch.float64)
    stds = torch.tensor([[0.1, 0.3], [0.2, 0.2], [0.4, 0.1]], dtype=torch.float64)
    weights = torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64)
    model = GaussianMixtureDenoiser(means, stds, weights, torch.linspace(0.999, 0.01, 1000))
    x = torch.randn(7, 2, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(_log_density(x, means, stds, weights, abar).sum(), x)
    eps = model.eps(x.detach(), torch.tensor(abar, dtype=torch.float64), torch.zeros(7, dtype=torch.long))
    assert torch.allclose(eps, -math.sqrt(1 - abar) * grad, atol=1e-10)


def test_abar_at_integer_timesteps_is_the_table_and_interpolates_sigma_between():
    ac = DDIMScheduler().alphas_cumprod
    assert abar_at_timestep(ac, 500).item() == pytest.approx(float(ac[500]), rel=1e-9)
    mid = abar_at_timestep(ac, 500.5).item()
    assert float(ac[501]) < mid < float(ac[500])


def test_prediction_types_agree_on_x0():
    ac = DDIMScheduler().alphas_cumprod
    means = torch.tensor([[0.3, -0.3]])
    x = torch.randn(5, 2)
    t = torch.tensor(400)
    abar = float(ac[400])
    out = {
        p: GaussianMixtureDenoiser(means, 0.2, None, ac, prediction_type=p)(x, t)
        for p in ("epsilon", "sample", "v_prediction")
    }
    x0_from_eps = (x - math.sqrt(1 - abar) * out["epsilon"]) / math.sqrt(abar)
    x0_from_v = math.sqrt(abar) * x - math.sqrt(1 - abar) * out["v_prediction"]
    assert torch.allclose(x0_from_eps, out["sample"], atol=1e-5)
    assert torch.allclose(x0_from_v, out["sample"], atol=1e-5)


def test_chain_success_checker_tells_coherent_from_switching_plans():
    chain = ToyChain(6)
    plans = torch.tensor(
        [
            [0.0, 0.7, 0.8, 0.75, 0.7, 0.1],  # one sign: success
            [0.0, -0.7, -0.8, -0.75, -0.7, 0.0],  # one sign: success
            [0.0, 0.7, 0.8, -0.75, -0.7, 0.0],  # switches sign
            [0.0, 0.7, 0.0, 0.75, 0.7, 0.0],  # an averaged (mode-mixed) value
            [0.9, 0.7, 0.8, 0.75, 0.7, 0.0],  # start far from its distribution
        ]
    )
    assert chain.success(plans).tolist() == [True, True, False, False, False]


def test_chain_rejects_a_short_horizon():
    with pytest.raises(ValueError, match="horizon"):
        ToyChain(2)
