"""Unit tests of the direct learned-action policies' pieces: each test's name says the property it proves.

Covers OpenVLA's action tokens and percentile normalisation, the diffusion schedules and samplers (DP's DDIM,
Octo's DDPM), ACT's KL and temporal-ensembling weights, Octo's block-causal attention, the runner's chunk
bookkeeping under per-instance resets, the data format's windows and validation, configuration and CLI errors.
Fast (a few seconds in all); the learning tests are in test_direct_policies.py.
"""

import dataclasses
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from proposals.direct import act as act_module  # noqa: E402
from proposals.direct.base import DirectPolicy, ExecutionSpec, TrainSettings, policy_class, preset  # noqa: E402
from proposals.direct.cli import main  # noqa: E402
from proposals.direct.common import ExponentialMovingAverage, FeatureNormaliser  # noqa: E402
from proposals.direct.data import (DataShape, DemonstrationSet, Episode, ObservationWindow, ShardMetadata,  # noqa: E402
                                   WindowSpec, load_episodes, save_shard, validate_episode)
from proposals.direct.diffusion import (NoiseSchedule, ddim_step, ddim_timesteps, ddpm_step,  # noqa: E402
                                        squared_cosine_betas)
from proposals.direct.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig  # noqa: E402
from proposals.direct.octo import OBSERVATION, READOUT, TASK, TokenLayout  # noqa: E402
from proposals.direct.openvla_tokens import ActionTokenizer  # noqa: E402
from proposals.direct.runner import ObservationBatch, make_runner  # noqa: E402
from proposals.direct.synthetic import SyntheticTask, generate_episodes  # noqa: E402

SHAPE = DataShape(views=2, image_height=32, image_width=32, proprio_dim=14, instruction_length=8, vocabulary_size=20)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


def random_window(shape: DataShape, batch: int, horizon: int, seed: int = 0) -> ObservationWindow:
    g = torch.Generator().manual_seed(seed)
    return ObservationWindow(
        images=torch.randint(0, 256, (batch, horizon, shape.views, shape.image_height, shape.image_width, 4),
                             generator=g, dtype=torch.uint8),
        proprio=torch.randn(batch, horizon, shape.proprio_dim, generator=g),
        observation_valid=torch.ones(batch, horizon, dtype=torch.bool),
        instruction_embedding=torch.nn.functional.normalize(torch.randn(batch, 384, generator=g), dim=-1),
        instruction_tokens=torch.randint(1, shape.vocabulary_size, (batch, shape.instruction_length), generator=g))


# ------------------------------------------------------------------------------------------- OpenVLA tokens
def test_action_tokens_round_trip_within_half_a_bin_and_cover_all_256_bins():
    tokenizer = ActionTokenizer(256)
    values = torch.linspace(-1.0, 1.0, 100_001)
    tokens = tokenizer.encode(values)
    assert tokens.min() == 0 and tokens.max() == 255 and tokens.unique().numel() == 256
    assert (tokenizer.decode(tokens) - values).abs().max() <= 1.0 / 256 + 1e-6
    # Bins are uniform: every bin holds the same share of a uniform grid (to one sample).
    counts = torch.bincount(tokens, minlength=256)
    assert counts.max() - counts.min() <= 2
    # Out-of-range normalised actions saturate at the end bins.
    assert tokenizer.encode(torch.tensor([-7.0, 7.0])).tolist() == [0, 255]
    # Decoding then encoding a bin centre gives the same bin.
    all_bins = torch.arange(256)
    assert torch.equal(tokenizer.encode(tokenizer.decode(all_bins)), all_bins)


def test_openvla_targets_are_one_hot_by_default_and_an_ordinal_gaussian_with_label_smoothing():
    from proposals.direct.openvla_tokens import OpenVLAConfig, OpenVLATokens
    targets = torch.tensor([[0, 100, 255]])
    plain = OpenVLATokens(OpenVLAConfig(layers=1), SHAPE).target_distribution(targets)
    assert torch.equal(plain, torch.nn.functional.one_hot(targets, 256).float())
    smooth = OpenVLATokens(OpenVLAConfig(layers=1, label_smoothing_bins=4.0), SHAPE).target_distribution(targets)
    assert smooth.shape == (1, 3, 256) and torch.allclose(smooth.sum(-1), torch.ones(1, 3))
    assert smooth.argmax(-1).tolist() == [[0, 100, 255]]
    middle = smooth[0, 1]
    assert torch.allclose(middle[96], middle[104]) and middle[104] / middle[100] == pytest.approx(math.exp(-0.5), rel=1e-5)
    assert middle[:80].sum() < 1e-4  # five standard deviations away: nothing
    with pytest.raises(ValueError, match="label_smoothing_bins"):
        OpenVLAConfig(label_smoothing_bins=-1.0)


def test_percentile_normalisation_maps_1st_and_99th_percentiles_to_minus_one_and_one_and_clips_outliers():
    g = torch.Generator().manual_seed(0)
    values = torch.randn(20_000, 3, generator=g) * torch.tensor([0.01, 2.0, 0.5]) + torch.tensor([0.0, 1.0, -3.0])
    values[:50, 0] = 10.0  # outliers beyond the 99th percentile
    normaliser = FeatureNormaliser(3, "quantile").fit(values)
    q01, q99 = np.quantile(values.numpy().astype(np.float64), [0.01, 0.99], axis=0)
    assert torch.allclose(normaliser.normalise(torch.tensor(q01, dtype=torch.float32)), -torch.ones(3), atol=1e-4)
    assert torch.allclose(normaliser.normalise(torch.tensor(q99, dtype=torch.float32)), torch.ones(3), atol=1e-4)
    normalised = normaliser.normalise(values)
    assert normalised.min() >= -1.0 and normalised.max() <= 1.0
    assert torch.all(normalised[:50, 0] == 1.0)
    inside = (values > torch.tensor(q01, dtype=torch.float32)) & (values < torch.tensor(q99, dtype=torch.float32))
    restored = normaliser.denormalise(normalised)
    assert torch.allclose(restored[inside], values[inside], atol=1e-5, rtol=1e-5)


def test_normaliser_leaves_constant_dimensions_unscaled_instead_of_dividing_by_zero():
    values = torch.stack([torch.full((100,), 3.0), torch.linspace(0, 1, 100)], dim=1)
    for mode in ("mean_std", "limits", "quantile"):
        normaliser = FeatureNormaliser(2, mode).fit(values)
        assert normaliser.scale[0] == 1.0
        assert torch.isfinite(normaliser.normalise(values)).all()


def test_openvla_predicts_each_token_from_earlier_tokens_only():
    """Teacher forcing is causal: changing the 4th action token changes no logit before position 4."""
    cls = policy_class("openvla")
    policy = cls(preset("openvla", "ci")[0], SHAPE).eval()
    window = random_window(SHAPE, 2, 1)
    prefix, visible = policy.prefix(window)
    tokens = torch.tensor([[3, 100, 7, 250, 9], [0, 1, 2, 3, 4]])
    changed = tokens.clone()
    changed[:, 3] = 42
    with torch.no_grad():
        logits, logits_changed = (policy.action_logits(prefix, visible, t) for t in (tokens, changed))
    assert torch.allclose(logits[:, :4], logits_changed[:, :4], atol=1e-6)
    assert not torch.allclose(logits[:, 4:], logits_changed[:, 4:])


# ------------------------------------------------------------------------------------------- diffusion
def test_squared_cosine_schedule_follows_its_closed_form_and_is_capped():
    steps = 100
    betas = squared_cosine_betas(steps)
    alpha_bar = lambda f: math.cos((f + 0.008) / 1.008 * math.pi / 2) ** 2
    cumulative = torch.cumprod(1 - betas, 0)
    uncapped = betas < 0.999
    expected = torch.tensor([alpha_bar((t + 1) / steps) / alpha_bar(0) for t in range(steps)], dtype=torch.float64)
    assert torch.allclose(cumulative[uncapped], expected[uncapped], rtol=1e-9)
    assert torch.all(betas[1:] >= betas[:-1]) and betas.max() == 0.999 and betas.min() > 0
    assert betas[0] < 1e-3  # almost no noise at the first step
    assert ddim_timesteps(100, 10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


def point_mass_noise(schedule, sample, clean, timestep):
    """The exact noise of x_t for a data distribution concentrated at `clean`."""
    alpha_bar = schedule.alphas_cumprod[timestep]
    return (sample - alpha_bar.sqrt() * clean) / (1 - alpha_bar).sqrt()


def test_ddim_with_the_exact_noise_recovers_the_clean_sample_from_any_start():
    schedule = NoiseSchedule(100)
    g = torch.Generator().manual_seed(1)
    clean = torch.rand(8, 16, 6, generator=g) * 1.8 - 0.9
    sample = torch.randn(8, 16, 6, generator=g) * 3
    timesteps = ddim_timesteps(100, 10)
    for index, timestep in enumerate(timesteps):
        previous = timesteps[index + 1] if index + 1 < len(timesteps) else -1
        sample = ddim_step(schedule, sample, point_mass_noise(schedule, sample, clean, timestep), timestep, previous)
    assert torch.allclose(sample, clean, atol=1e-5)


def test_ddpm_with_the_exact_noise_recovers_the_clean_sample_despite_injected_noise():
    schedule = NoiseSchedule(20)
    g = torch.Generator().manual_seed(2)
    clean = torch.rand(8, 24, generator=g) * 4 - 2
    sample = torch.randn(8, 24, generator=g)
    for timestep in reversed(range(20)):
        noise = torch.randn(sample.shape, generator=g)
        sample = ddpm_step(schedule, sample, point_mass_noise(schedule, sample, clean, timestep), timestep, noise,
                           clip_sample=5.0)
    assert torch.allclose(sample, clean, atol=1e-4)


def test_diffusion_policy_ddim_sampling_is_a_deterministic_function_of_the_initial_noise():
    config = DiffusionPolicyConfig(trunk_widths=(8, 16), keypoints=8, image_feature_dim=16, language_feature_dim=16,
                                   down_dims=(16, 32, 64), step_embedding_dim=16)
    policy = DiffusionPolicy(config, SHAPE).eval()
    condition = policy.observation_features(random_window(SHAPE, 4, 2))
    noise = torch.randn(4, 16, 6, generator=torch.Generator().manual_seed(3))
    first, second = policy.sample_normalised(condition, noise), policy.sample_normalised(condition, noise.clone())
    assert torch.equal(first, second)
    other = policy.sample_normalised(condition, noise + 0.5)
    assert not torch.allclose(first, other)
    chunk_a = policy.predict_chunk(random_window(SHAPE, 4, 2), torch.Generator().manual_seed(9))
    chunk_b = policy.predict_chunk(random_window(SHAPE, 4, 2), torch.Generator().manual_seed(9))
    assert torch.equal(chunk_a, chunk_b)


def test_ema_decay_warms_up_as_diffusion_policy_and_averages_parameters():
    model = torch.nn.Linear(3, 2)
    ema = ExponentialMovingAverage(model, power=0.75, max_decay=0.9999)
    assert ema.decay() == 0.0
    ema.update(model)  # decay 0: the average becomes the weights
    assert torch.equal(ema.averaged.weight, model.weight)
    for _ in range(9):
        ema.update(model)
    assert ema.decay() == pytest.approx(1 - 11 ** -0.75)
    before = ema.averaged.weight.clone()
    with torch.no_grad():
        model.weight.add_(1.0)
    decay = ema.decay()
    ema.update(model)
    assert torch.allclose(ema.averaged.weight, decay * before + (1 - decay) * model.weight, atol=1e-6)
    ema.updates = 10 ** 9
    assert ema.decay() == 0.9999


# ------------------------------------------------------------------------------------------- ACT
def test_act_kl_term_is_zero_at_the_prior_and_matches_torch_distributions():
    mean = torch.randn(5, 32)
    log_variance = torch.randn(5, 32) * 0.3
    prior = torch.distributions.Normal(torch.zeros(32), torch.ones(32))
    posterior = torch.distributions.Normal(mean, (0.5 * log_variance).exp())
    expected = torch.distributions.kl_divergence(posterior, prior).sum(-1).mean()
    assert torch.allclose(act_module.kl_to_standard_normal(mean, log_variance), expected, atol=1e-5)
    assert act_module.kl_to_standard_normal(torch.zeros(4, 8), torch.zeros(4, 8)) == 0


def test_act_l1_ignores_actions_past_the_episode_end():
    config = preset("act", "ci")[0]
    policy = policy_class("act")(config, SHAPE).eval()
    window = random_window(SHAPE, 3, 1)
    actions = torch.randn(3, config.chunk_size, 6)
    valid = torch.ones(3, config.chunk_size, dtype=torch.bool)
    valid[:, 6:] = False
    from proposals.direct.data import TrainingBatch
    changed = actions.clone()
    changed[:, 6:] += 5.0
    losses = []
    for a in (actions, changed):
        _, metrics = policy.loss(TrainingBatch(window, a, valid), torch.Generator().manual_seed(0))
        losses.append(metrics["l1"])
    # The CVAE encoder also masks padded actions, so z and the whole loss are unchanged.
    assert losses[0] == pytest.approx(losses[1], abs=1e-6)


# ------------------------------------------------------------------------------------------- Octo
def test_octo_attention_is_block_causal_with_read_only_readouts():
    layout = TokenLayout.build(task_tokens=2, observation_tokens_per_step=3, readout_tokens=1, window=2)
    mask = layout.attention_mask()
    kinds, steps = torch.tensor(layout.kinds), torch.tensor(layout.timesteps)
    index = lambda kind, step: ((kinds == kind) & (steps == step)).nonzero().squeeze(1)
    task, obs0, obs1 = index(TASK, -1), index(OBSERVATION, 0), index(OBSERVATION, 1)
    read0, read1 = index(READOUT, 0), index(READOUT, 1)
    sees = lambda queries, keys: mask[queries][:, keys]
    assert sees(task, task).all() and not sees(task, torch.cat([obs0, obs1, read0, read1])).any()
    assert sees(obs0, torch.cat([task, obs0])).all() and not sees(obs0, torch.cat([obs1, read0, read1])).any()
    assert sees(obs1, torch.cat([task, obs0, obs1])).all() and not sees(obs1, torch.cat([read0, read1])).any()
    assert sees(read0, torch.cat([task, obs0, read0])).all() and not sees(read0, torch.cat([obs1, read1])).any()
    assert sees(read1, torch.cat([task, obs0, obs1, read0, read1])).all()
    non_readouts = torch.cat([task, obs0, obs1])
    assert not sees(non_readouts, torch.cat([read0, read1])).any()  # readouts only read
    assert mask.diagonal().all()


def test_octo_readout_of_a_timestep_does_not_depend_on_later_or_padded_observations():
    config = preset("octo", "ci")[0]
    policy = policy_class("octo")(config, SHAPE).eval()
    window = random_window(SHAPE, 2, config.window)
    later_changed = window._replace(images=window.images.clone(), proprio=window.proprio.clone())
    later_changed.images[:, 1] = 255 - later_changed.images[:, 1]
    later_changed.proprio[:, 1] += 3.0
    with torch.no_grad():
        base, changed = policy.readout_embeddings(window), policy.readout_embeddings(later_changed)
    assert torch.allclose(base[:, 0], changed[:, 0], atol=1e-5)  # timestep 0 cannot see timestep 1
    assert not torch.allclose(base[:, 1], changed[:, 1], atol=1e-3)
    padded = window._replace(observation_valid=torch.tensor([[False, True]] * 2))
    padded_changed = padded._replace(images=window.images.clone())
    padded_changed.images[:, 0] = 0
    with torch.no_grad():
        a, b = policy.readout_embeddings(padded)[:, 1], policy.readout_embeddings(padded_changed)[:, 1]
    assert torch.allclose(a, b, atol=1e-5)  # a padded timestep's content is invisible


# ------------------------------------------------------------------------------------------- runner
@dataclasses.dataclass(frozen=True)
class EchoConfig:
    observation_horizon: int = 2
    chunk: int = 16
    mode: str = "receding"
    executed: int = 8
    offset: int = 1


class EchoPolicy(DirectPolicy):
    """A stand-in whose chunk[b, j] = 1000 * (the newest observation's proprio[0]) + j, all 6 dimensions,
    and which records every window it was queried with: the runner's bookkeeping becomes readable."""
    name = "echo"
    config_class = EchoConfig
    original_parameters = 1.0
    original_description = "test stand-in"

    def __init__(self, config, shape):
        super().__init__(config, shape, "mean_std", "mean_std")
        self.unused = torch.nn.Parameter(torch.zeros(1))
        self.queries = []

    @property
    def window_spec(self):
        return WindowSpec(self.config.observation_horizon, 0, self.config.chunk)

    @property
    def execution(self):
        if self.config.mode == "ensemble":
            return ExecutionSpec("ensemble", ensemble_decay=0.01)
        return ExecutionSpec("receding", executed_steps=self.config.executed, chunk_offset=self.config.offset)

    def predict_chunk(self, observation, generator):
        self.queries.append(observation)
        newest = observation.proprio[:, -1, 0]
        chunk = 1000.0 * newest[:, None] + torch.arange(self.config.chunk, dtype=torch.float32)[None]
        return chunk[..., None].expand(-1, -1, 6).clone()


def observation_batch(values, shape=SHAPE) -> ObservationBatch:
    """Observations whose proprio[0] (and the image's first pixel) carry one number per instance."""
    values = torch.as_tensor(values, dtype=torch.float32)
    batch = values.shape[0]
    images = torch.zeros(batch, shape.views, shape.image_height, shape.image_width, 4, dtype=torch.uint8)
    images[:, 0, 0, 0, 0] = values.to(torch.uint8)
    proprio = torch.zeros(batch, shape.proprio_dim)
    proprio[:, 0] = values
    return ObservationBatch(images, torch.zeros(batch, 384), torch.ones(batch, shape.instruction_length,
                                                                        dtype=torch.int32), proprio)


def test_receding_runner_replans_every_8_steps_per_instance_and_executes_indices_1_to_8():
    policy = EchoPolicy(EchoConfig(), SHAPE)
    runner = make_runner(policy, batch_size=3, device="cpu")
    resets = {5: [False, True, False], 11: [True, False, False]}  # instance 1 at step 5, instance 0 at step 11
    since_reset = [0, 0, 0]
    plan_source = [None] * 3
    for step in range(30):
        if step in resets:
            runner.reset(torch.tensor(resets[step]))
            since_reset = [0 if r else s for r, s in zip(resets[step], since_reset)]
        values = [step * 3 + i for i in range(3)]  # a distinct observation id per instance and step
        action = runner.act(observation_batch(values))
        for i in range(3):
            replan = since_reset[i] % 8 == 0
            assert bool(runner.replanned[i]) == replan, (step, i)
            if replan:
                plan_source[i] = values[i]
            expected = 1000.0 * plan_source[i] + 1 + since_reset[i] % 8  # chunk index To - 1 + k
            assert torch.all(action[i] == expected), (step, i, action[i], expected)
            since_reset[i] += 1


def test_runner_history_repeats_the_first_observation_after_a_reset_and_marks_it_padding():
    policy = EchoPolicy(EchoConfig(executed=1, offset=0), SHAPE)
    runner = make_runner(policy, batch_size=2, device="cpu")
    runner.act(observation_batch([10, 20]))
    runner.act(observation_batch([11, 21]))
    runner.reset(torch.tensor([False, True]))
    runner.act(observation_batch([12, 22]))
    first, second, third = policy.queries
    assert first.proprio[:, :, 0].tolist() == [[10, 10], [20, 20]]
    assert first.observation_valid.tolist() == [[False, True], [False, True]]
    assert second.proprio[:, :, 0].tolist() == [[10, 11], [20, 21]]
    assert second.observation_valid.all()
    assert third.proprio[:, :, 0].tolist() == [[11, 12], [22, 22]]
    assert third.observation_valid.tolist() == [[True, True], [False, True]]
    assert torch.equal(third.images[1, 0], third.images[1, 1])


def test_ensemble_runner_averages_overlapping_chunks_with_weights_exp_minus_0_01_i_oldest_first():
    chunk = 5
    policy = EchoPolicy(EchoConfig(observation_horizon=1, chunk=chunk, mode="ensemble"), SHAPE)
    runner = make_runner(policy, batch_size=2, device="cpu")
    predictions = [[], []]  # per instance: (observation id) of every chunk since its last reset
    for step in range(14):
        if step == 7:
            runner.reset(torch.tensor([True, False]))
            predictions[0] = []
        values = [step + 1, 100 + step]
        action = runner.act(observation_batch(values))
        for i in range(2):
            predictions[i].append(values[i])
            covering = predictions[i][-chunk:]  # oldest first; the newest predicted this period
            actions = [1000.0 * v + (len(covering) - 1 - n) for n, v in enumerate(covering)]
            weights = [math.exp(-0.01 * n) for n in range(len(covering))]
            expected = sum(w * a for w, a in zip(weights, actions)) / sum(weights)
            assert action[i, 0].item() == pytest.approx(expected, rel=1e-6), (step, i)
    assert runner.replanned.all()


def test_runner_rejects_observations_of_the_wrong_shape_or_dtype_naming_the_field():
    runner = make_runner(EchoPolicy(EchoConfig(), SHAPE), batch_size=2, device="cpu")
    good = observation_batch([1, 2])
    with pytest.raises(ValueError, match=r"observation\.proprio must be torch.float32 of shape \(2, 14\)"):
        runner.act(good._replace(proprio=torch.zeros(2, 13)))
    with pytest.raises(ValueError, match=r"observation\.images must be torch.uint8"):
        runner.act(good._replace(images=good.images.float()))
    with pytest.raises(ValueError, match=r"observation\.instruction_embedding"):
        runner.act(good._replace(instruction_embedding=torch.zeros(3, 384)))
    with pytest.raises(ValueError, match="reset mask must be bool of shape"):
        runner.reset(torch.tensor([1, 0]))
    with pytest.raises(TypeError, match="ObservationBatch"):
        runner.act(tuple(good))
    runner.act(good._replace(proprio=good.proprio.numpy()))  # numpy (and DLPack) arrays are accepted


def test_policies_reject_observation_windows_of_the_wrong_horizon_naming_the_field():
    policy = DiffusionPolicy(preset("dp", "ci")[0], SHAPE)
    with pytest.raises(ValueError, match=r"dp: observation\.images must be torch.uint8 of shape \(2, 2, 2, 32, 32, 4\), "
                                         r"got torch.uint8 of shape \(2, 1, 2, 32, 32, 4\)"):
        policy.predict_chunk(random_window(SHAPE, 2, 1), None)


# ------------------------------------------------------------------------------------------- data
def small_episodes(count=3, steps=4):
    task = SyntheticTask(episode_steps=max(steps, 2))
    return generate_episodes(task, count, seed=0), task.metadata()


@pytest.mark.parametrize("suffix", [".npz", ".safetensors"])
def test_shards_round_trip_episodes_exactly_in_both_formats(tmp_path, suffix):
    episodes, metadata = small_episodes()
    path = save_shard(tmp_path / f"shard{suffix}", episodes, metadata)
    loaded, loaded_metadata = load_episodes(path)
    assert loaded_metadata == metadata
    for original, restored in zip(episodes, loaded, strict=True):
        for name in Episode._fields:
            assert np.array_equal(getattr(original, name), getattr(restored, name))


def test_windows_edge_pad_inside_their_own_episode_and_flag_the_padding(tmp_path):
    episodes, metadata = small_episodes(count=2, steps=4)
    dataset = DemonstrationSet.from_shards([save_shard(tmp_path / "s.npz", episodes, metadata)])
    spec = WindowSpec(observation_horizon=2, action_offset=-1, action_count=4)
    batch = dataset.window(torch.tensor([4, 7]), spec)  # the first and last step of episode 1
    first, last = episodes[1].action[0], episodes[1].action[-1]
    assert torch.equal(batch.observation.proprio[0, 0], batch.observation.proprio[0, 1])  # repeated first step
    assert batch.observation.observation_valid.tolist() == [[False, True], [True, True]]
    assert np.array_equal(batch.actions[0, :2].numpy(), np.stack([first, first]))
    assert batch.action_valid[0].tolist() == [False, True, True, True]
    assert np.array_equal(batch.actions[1, 1:].numpy(), np.stack([last] * 3))  # never episode 0's or beyond
    assert batch.action_valid[1].tolist() == [True, True, False, False]


def test_episode_validation_names_the_field_and_the_expected_dtype_and_shape():
    episodes, metadata = small_episodes(count=1)
    episode = episodes[0]
    with pytest.raises(ValueError, match=r"images must be uint8 of shape \(T, V, H, W, 4\), got float64"):
        validate_episode(episode._replace(images=episode.images.astype(np.float64)))
    with pytest.raises(ValueError, match="images must have 4 channels"):
        validate_episode(episode._replace(images=episode.images[..., :3]))
    bad = episode.proprio.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="proprio contains non-finite values"):
        validate_episode(episode._replace(proprio=bad))
    with pytest.raises(ValueError, match=r"instruction_tokens must lie in \[0, 5\)"):
        validate_episode(episode, vocabulary_size=5)
    with pytest.raises(ValueError, match="action has"):
        validate_episode(episode._replace(action=episode.action[:-1]))
    with pytest.raises(TypeError, match="proprio must be a numpy array"):
        validate_episode(episode._replace(proprio=list(episode.proprio)))


def test_shard_lists_must_agree_and_a_single_path_is_refused(tmp_path):
    episodes, metadata = small_episodes(count=1)
    a = save_shard(tmp_path / "a.npz", episodes, metadata)
    b = save_shard(tmp_path / "b.npz", episodes, dataclasses.replace(metadata, policy_rate_hz=50.0))
    with pytest.raises(ValueError, match=r"shard b.npz: metadata fields \['policy_rate_hz'\] differ"):
        DemonstrationSet.from_shards([a, b])
    with pytest.raises(TypeError, match="list of shard paths"):
        DemonstrationSet.from_shards(str(a))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        DemonstrationSet.from_shards([tmp_path / "missing.npz"])
    with pytest.raises(ValueError, match="ShardMetadata.depth_range_m"):
        ShardMetadata(depth_range_m=(1.0, 0.5))


# ------------------------------------------------------------------------------------------- settings, CLI
def test_settings_and_configs_name_the_field_and_its_limit():
    with pytest.raises(ValueError, match="TrainSettings.steps must be an integer >= 1, got 0"):
        TrainSettings(steps=0, batch_size=8, learning_rate=1e-3, weight_decay=0.0)
    with pytest.raises(ValueError, match="TrainSettings.schedule must be one of"):
        TrainSettings(steps=1, batch_size=8, learning_rate=1e-3, weight_decay=0.0, schedule="linear")
    with pytest.raises(ValueError, match="prediction_horizon must be a multiple of 4"):
        DiffusionPolicyConfig(prediction_horizon=18)
    with pytest.raises(ValueError, match="unknown policy 'bc'"):
        policy_class("bc")
    with pytest.raises(ValueError, match="unknown config 'huge'"):
        preset("dp", "huge")


def test_learning_rate_schedules_warm_up_linearly_then_decay_as_stated():
    cosine = TrainSettings(steps=110, batch_size=1, learning_rate=1.0, weight_decay=0.0, warmup_steps=10)
    assert cosine.learning_rate_factor(0) == pytest.approx(0.1)
    assert cosine.learning_rate_factor(9) == pytest.approx(1.0)
    assert cosine.learning_rate_factor(60) == pytest.approx(0.5)
    assert cosine.learning_rate_factor(110) == pytest.approx(0.0, abs=1e-12)
    rsqrt = dataclasses.replace(cosine, schedule="rsqrt")
    assert rsqrt.learning_rate_factor(39) == pytest.approx(0.5)
    assert dataclasses.replace(cosine, schedule="constant").learning_rate_factor(100) == 1.0


def test_cli_errors_name_the_option_and_its_limit(tmp_path, capsys):
    episodes, metadata = small_episodes(count=1)
    shard = str(save_shard(tmp_path / "a.npz", episodes, metadata))
    base = ["train", "act", "--data", shard, "--val", shard, "--out", str(tmp_path / "out")]
    cases = [
        (base + ["--seed", "-1"], "argument --seed: must be an integer in [0, 2^63), got -1"),
        (base + ["--steps", "0"], "argument --steps: must be an integer >= 1, got 0"),
        (base + ["--config", "huge"], "argument --config: invalid choice: 'huge'"),
        (base + ["--device", "gpu"], "argument --device: must be auto, cpu, cuda or cuda:<index>"),
        (["train", "act", "--data", str(tmp_path / "none.npz"), "--val", shard, "--out", "x"],
         "argument --data: shard"),
        (["train", "act", "--data", str(tmp_path / "a.txt"), "--val", shard, "--out", "x"],
         "argument --data: a shard must end in one of"),
        (["train", "bc", "--data", shard, "--val", shard, "--out", "x"], "argument policy: invalid choice: 'bc'"),
        (["train", "act", "--data", shard, "--val", shard, "--out", shard], f"argument --out: '{shard}' exists and"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err, argv
