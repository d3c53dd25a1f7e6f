"""The observation pipeline: environment State -> cameras + microphone stream -> front-end -> obs.

``Pipeline(env, audio_config, geometry, obs_config)`` joins the two halves of the simulator that
never import each other (``envs`` and ``audio``). Per control step (30 Hz):

* the environment steps (physics substeps in one ``lax.scan``);
* both cameras are rendered at the policy's resolution (``obs["rgb"]``, uint8 (2, H, W, 3));
* every ``30 / audio_rate_hz`` steps (every third step at the paper's 10 Hz) the next audio hop
  (``fs / audio_rate_hz`` samples, 0.1 s) is rendered for all microphones with the source where it
  is now and on or off as the task says (the exploratory task's speed trigger lives in the
  environment's ``info["source_active"]``), the 1.0 s window advances, and the front-end
  recomputes the acoustic spatial map and the Spotforming spectrogram (NMF warm-started from the
  previous update); in between, the features are held.

The observation dict has the policy contract's keys: ``rgb`` uint8 (2, H, W, 3), ``spatial_map``
float32 (H, W, n_arrays), ``spectrogram`` float32 (H, W), ``state`` float32 (9,); and three small
vectors for the diagnostic conditions (``oracle*``, not in the paper; :func:`privileged_obs`):
``objects`` float32 (10,), ``truth`` float32 (6,) and ``heard`` float32 (2 + N_BANDS,).

Everything is pure and jittable; ``jax.vmap`` ``reset`` over keys and ``step`` over states, or
use :meth:`Pipeline.step_batch` for a batch reset together (one audio ``lax.cond`` for the whole
batch instead of a select that runs the front-end at every step). On the CPU the physics
substeps are unrolled (``ObsConfig.unroll_physics``): XLA runs a substep scan nested in a scan
over control steps about 50x slower there.

Carried state per environment (:class:`PipelineState`, paper setup: 32 microphones, 1.0 s window,
order-3 room, 224 px, 4 arrays): the microphone stream (1.0 s ring buffer 2.05 MB + reverberant
tail 0.26 MB), the NMF warm start (257 x 4 bins x 50 components + 50 x 63 frames, about 0.2 MB),
the held features (spatial map 0.8 MB, spectrogram 0.2 MB in float32), the MJX data (about
10 kB) and the last observation (including the rendered images, 0.3 MB at 224 px): about 4 MB in
all, 16 GB for 4096 environments; at 96 px about 3 MB. :func:`state_nbytes` measures it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from s2a2_jax import vocab

CONTROL_HZ = 30


@dataclasses.dataclass(frozen=True)
class ObsConfig:
    """What the policy observes and how often the audio features update.

    Attributes:
        image_size: side (px) of the square camera images, map and spectrogram (224 in the paper).
        audio_rate_hz: acoustic update rate; must divide the 30 Hz control rate (1, 2, 3, 5, 6,
            10, 15 or 30; the paper uses 10 and its sensitivity analysis sweeps it).
        render: render the cameras (False leaves ``rgb`` zero, for audio-only studies / speed).
        sound_seed: seed of the synthesized sounds A and B.
        random_sound_offset: start each episode at a random point of the looped sound.
        audio_preroll: the sound plays and the front-end runs for one window before the episode
            starts (the hops before step 0, with the scene as reset), so the first observation
            sees a full window as a robot whose microphones were already on does. False: the
            stream starts silent at reset and the first features see one hop of sound in a
            window of zeros (measured on localization: the map's peak was then on the silent
            object in 20% of first steps; datasets collected before this setting existed).
        unroll_physics: run the control step's physics substeps as straight-line code instead
            of the environment's substep ``lax.scan``. None: on the CPU only. Measured here
            (2-core CPU, 7 substeps, solver 30/20): inside a ``lax.scan`` over control steps
            (collection, evaluation) the nested substep scan costs about 200 ms per control
            step, the unrolled substeps about 4 ms; one ``env.step`` per call costs about 5 ms.
    """

    image_size: int = 224
    audio_rate_hz: int = 10
    render: bool = True
    sound_seed: int = 0
    random_sound_offset: bool = True
    unroll_physics: bool | None = None
    audio_preroll: bool = True

    def __post_init__(self):
        if not (isinstance(self.image_size, int) and self.image_size >= 8):
            raise ValueError(f"image_size must be an int >= 8, got {self.image_size!r}")
        if self.audio_rate_hz not in (1, 2, 3, 5, 6, 10, 15, 30):
            raise ValueError(
                f"audio_rate_hz must divide the {CONTROL_HZ} Hz control rate "
                f"(1, 2, 3, 5, 6, 10, 15, 30), got {self.audio_rate_hz!r}"
            )

    @property
    def steps_per_audio_update(self) -> int:
        return CONTROL_HZ // self.audio_rate_hz


@struct.dataclass
class PipelineState:
    """Per-environment carried state (vmap adds a leading axis).

    Attributes:
        env: the environment's ``State``.
        stream: the microphone stream (``audio.room.StreamState``).
        frontend: the front-end's carried state (NMF warm start, previous maps).
        features: the held acoustic features (``spatial_map``, ``spectrogram``, ``peak_xy``).
        obs: the latest observation dict.
        t: () int32 control steps since reset.
        sound_offset: () int32 start sample in the looped sound.
    """

    env: Any
    stream: Any
    frontend: Any
    features: dict
    obs: dict
    t: jax.Array
    sound_offset: jax.Array


class Pipeline:
    """Environment + cameras + room acoustics + audio front-end, one pure step.

    Args:
        env: an environment from ``envs.make``.
        audio_config: an ``audio.frontend.AudioConfig`` (default: the ``sim`` preset at the
            observation resolution).
        geometry: an ``audio.arrays.ArrayGeometry`` (default: the simulation layout around the
            scene's workspace centre in the table plane).
        obs_config: :class:`ObsConfig`.
        room: an ``audio.room.ShoeBox`` (default: the paper's 10 x 10 x 3 m room, order 3).
    """

    def __init__(self, env, audio_config=None, geometry=None, obs_config=None, room=None):
        from audio import arrays, frontend, sources
        from audio import room as room_mod
        from envs import scene

        self.env = env
        self.obs_config = obs_config or ObsConfig()
        oc = self.obs_config
        if geometry is None:
            geometry = arrays.sim_layout(center_xy=scene.WORKSPACE_CENTER_XY_M, z=scene.TABLE_Z_M)
        self.geometry = geometry
        if audio_config is None:
            audio_config = frontend.AudioConfig.preset("sim")
        audio_config = _with_size(audio_config, oc.image_size)
        self.audio_config = audio_config
        self.room = room or room_mod.ShoeBox(
            size_m=scene.ROOM_SIZE_M, absorption=DEFAULT_ABSORPTION, max_order=3, fs=16000
        )
        fs = self.room.fs
        self.hop = int(round(fs / oc.audio_rate_hz))
        self.window_samples = int(round(fs * _window_s(audio_config)))
        # The ring buffer holds a whole number of hops >= the window; the front-end reads the
        # last ``window_samples`` of it (exact at rates dividing fs, e.g. 10 Hz: 10 hops).
        n_hops = -(-self.window_samples // self.hop)
        #: Audio updates before step 0 (:attr:`ObsConfig.audio_preroll`): the window is full at
        #: the first observation.
        self.preroll_hops = n_hops - 1 if oc.audio_preroll else 0
        self._stream0 = room_mod.init_stream(
            self.room, geometry.mic_pos, hop=self.hop, window_s=n_hops * self.hop / fs
        )
        self._room_mod = room_mod
        self.frontend = frontend.FrontEnd(audio_config, geometry)
        self._fe0 = self.frontend.init(None)
        self.sounds = jnp.asarray(_sound_table(sources, fs, oc.sound_seed))
        self._render = None
        if oc.render:
            import envs

            self._render = envs.render

    # -- pieces ------------------------------------------------------------------------------

    def with_obs_config(self, **changes) -> Pipeline:
        """The same environment, arrays, room and front-end with ``ObsConfig`` fields changed
        (for example ``render=False`` for an evaluation whose condition sees no image)."""
        oc = dataclasses.replace(self.obs_config, **changes)
        return Pipeline(self.env, self.audio_config, self.geometry, oc, self.room)

    @property
    def unroll_physics(self) -> bool:
        u = self.obs_config.unroll_physics
        return jax.default_backend() == "cpu" if u is None else bool(u)

    def env_step(self, env_state, action):
        """``env.step(env_state, action, unroll=self.unroll_physics)``: the physics substeps
        unrolled when :attr:`unroll_physics` is set (the same operations as the scanned form)."""
        return self.env.step(env_state, action, unroll=self.unroll_physics)

    def _images(self, env_state) -> jax.Array:
        s = self.obs_config.image_size
        if self._render is None:
            return jnp.zeros((2, s, s, 3), jnp.uint8)
        return self._render(self.env, env_state, size=(s, s))

    def _audio_update(self, stream, fe_state, env_state, t_update, offset):
        info = env_state.info
        sid = jnp.asarray(info["sound_id"], jnp.int32)
        start = offset + t_update * self.hop
        n = self.sounds.shape[1]
        idx = (start + jnp.arange(self.hop)) % n
        block = self.sounds[sid, idx]
        stream, _ = self._room_mod._render_block_core(
            self.room, stream, info["source_pos"], info["source_active"], block
        )
        window = self._room_mod.read_window(stream)[:, -self.window_samples :]
        fe_state, feats = self.frontend.update(fe_state, window)
        keep = ("spatial_map", "spectrogram", "peak_xy")
        return stream, fe_state, {k: feats[k] for k in keep}

    def _obs(self, env_state, features) -> dict:
        return {
            "rgb": self._images(env_state),
            "spatial_map": features["spatial_map"].astype(jnp.float32),
            "spectrogram": features["spectrogram"].astype(jnp.float32),
            "state": env_state.obs["state"].astype(jnp.float32),
            **privileged_obs(env_state.info, features),
        }

    # -- public API ----------------------------------------------------------------------------

    @staticmethod
    def env_key(key: jax.Array) -> jax.Array:
        """The key ``reset(key)`` passes to ``env.reset`` (to replay an expert's episode)."""
        return jax.random.split(key)[0]

    def reset(self, key: jax.Array) -> PipelineState:
        """Starts an episode; the first audio update happens at reset, after
        :attr:`preroll_hops` updates of the scene as reset (``ObsConfig.audio_preroll``), so the
        first observation already carries acoustic features of a full window."""
        k_env, k_off = jax.random.split(key)
        env_state = self.env.reset(k_env)
        n = self.sounds.shape[1]
        offset = (
            jax.random.randint(k_off, (), 0, n)
            if self.obs_config.random_sound_offset
            else jnp.zeros((), jnp.int32)
        )

        def preroll(carry, u):
            stream, fe = carry
            stream, fe, _ = self._audio_update(stream, fe, env_state, u, offset)
            return (stream, fe), None

        carry = (self._stream0, self._fe0)
        if self.preroll_hops:
            carry, _ = jax.lax.scan(
                preroll, carry, jnp.arange(-self.preroll_hops, 0, dtype=jnp.int32)
            )
        stream, fe_state, feats = self._audio_update(
            *carry, env_state, jnp.zeros((), jnp.int32), offset
        )
        return PipelineState(
            env=env_state,
            stream=stream,
            frontend=fe_state,
            features=feats,
            obs=self._obs(env_state, feats),
            t=jnp.zeros((), jnp.int32),
            sound_offset=offset.astype(jnp.int32),
        )

    def step(self, ps: PipelineState, action: jax.Array):
        """One control step. Returns ``(new_state, obs)``."""
        env_state = self.env_step(ps.env, action)
        t = ps.t + 1
        k = self.obs_config.steps_per_audio_update

        def update(args):
            stream, fe, _feats = args
            return self._audio_update(stream, fe, env_state, t // k, ps.sound_offset)

        def hold(args):
            return args

        stream, fe_state, feats = jax.lax.cond(
            t % k == 0, update, hold, (ps.stream, ps.frontend, ps.features)
        )
        return self._advance(ps, env_state, t, stream, fe_state, feats, self._obs)

    def step_batch(self, ps: PipelineState, actions: jax.Array):
        """One control step of a batch of environments that run in lock step.

        Equal to ``jax.vmap(self.step)`` for a batch reset together (every ``ps.t`` equal), but
        the audio update runs only on update steps: under ``vmap`` the per-environment
        ``lax.cond`` of :meth:`step` becomes a select that computes the front-end at every
        control step (3x its cost at 10 Hz). Here one ``lax.cond`` on the shared step count
        (``ps.t[0]``) wraps the vmapped update.

        Args:
            ps: a batched :class:`PipelineState` (leading axis B), all at the same step.
            actions: (B, 9).

        Returns:
            ``(new_state, obs)`` with leading axis B.
        """
        env_state = jax.vmap(self.env_step)(ps.env, actions)
        t = ps.t + 1
        k = self.obs_config.steps_per_audio_update

        def update(args):
            stream, fe, _feats = args
            return jax.vmap(self._audio_update)(stream, fe, env_state, t // k, ps.sound_offset)

        def hold(args):
            return args

        stream, fe_state, feats = jax.lax.cond(
            t[0] % k == 0, update, hold, (ps.stream, ps.frontend, ps.features)
        )
        return self._advance(ps, env_state, t, stream, fe_state, feats, jax.vmap(self._obs))

    @staticmethod
    def _advance(ps, env_state, t, stream, fe_state, feats, obs_fn):
        obs = obs_fn(env_state, feats)
        new = PipelineState(
            env=env_state,
            stream=stream,
            frontend=fe_state,
            features=feats,
            obs=obs,
            t=t,
            sound_offset=ps.sound_offset,
        )
        return new, obs

    def rollout_actions(self, key: jax.Array, actions: jax.Array):
        """Replays ``actions`` (T, 9) from ``reset(key)``; returns per-step observations and
        acoustic-scene info, each with a leading T axis (the observation *before* each action is
        at index t: ``obs[0]`` is the reset observation)."""
        ps = self.reset(key)

        def body(ps, a):
            rec = {
                "obs": ps.obs,
                "source_pos": ps.env.info["source_pos"],
                "source_active": ps.env.info["source_active"],
                "peak_xy": ps.features["peak_xy"],
                "success": ps.env.metrics["success"],
                "done": ps.env.done,
                "sound_id": ps.env.info["sound_id"],
            }
            ps, _ = self.step(ps, a)
            return ps, rec

        return jax.lax.scan(body, ps, actions)


#: Energy absorption of the room's walls. The paper does not give it; 0.3 is a furnished room
#: (RT60 about 0.5 s in a 10 x 10 x 3 m room by Sabine's formula).
DEFAULT_ABSORPTION = 0.3


#: Objects in the ``objects`` vector (tasks with one object pad the second with zeros).
MAX_OBJECTS = 2
#: Numbers per object in the ``objects`` vector: the centre (3) and the heading (2).
OBJECT_DIMS = 5
#: Frequency bands of the ``heard`` vector's spectrogram energies.
N_BANDS = 4
if vocab.VECTOR_DIMS != {"objects": OBJECT_DIMS * MAX_OBJECTS, "truth": 6, "heard": 2 + N_BANDS}:
    raise ImportError(f"vocab.VECTOR_DIMS {vocab.VECTOR_DIMS} disagrees with privileged_obs")


def band_energies(spectrogram: jax.Array, n_bands: int = N_BANDS) -> jax.Array:
    """Spectral shape of a Spotforming spectrogram (..., H frequency rows, W time columns):
    the mean over ``n_bands`` equal bands of rows, divided by the sum over bands (so
    independent of the loudness) -> (..., n_bands)."""
    h = spectrogram.shape[-2]
    edges = np.linspace(0, h, n_bands + 1).round().astype(int)
    bands = zip(edges[:-1], edges[1:], strict=True)
    e = jnp.stack([spectrogram[..., a:b, :].mean(axis=(-2, -1)) for a, b in bands], -1)
    return e / (e.sum(-1, keepdims=True) + 1e-6)


def privileged_obs(info: dict, features: dict) -> dict:
    """The vector observations of the diagnostic ``oracle*`` conditions (not in the paper).

    * ``objects`` (10,): per object its centre (m, room frame) and its heading as
      ``(cos 4 psi, sin 4 psi)`` (psi: the yaw of the cube's x axis; a cube looks the same every
      90 degrees, and the expert turns the gripper to it before grasping, so without it the
      wrist's target is unknowable); a one-object task pads zeros. The boxes are fixed per
      task, so their positions would be a constant input: left out.
    * ``truth`` (6,): the acoustic facts from the simulator: one-hot of which object sounds
      (``info["target_object"]``), one-hot of the sound id (A, B; it names the box in
      identification and li), and the sounding source's x, y (m, room frame): the true
      counterpart of ``heard``'s peak. Given only as a one-hot beside both centres, the
      policy must learn to select the object's position; with 100 demonstrations ACT reached
      3/20 that way against 10/20 from ``heard``'s position.
    * ``heard`` (2 + N_BANDS,): the front-end's own live estimate of the same facts, from the
      features the pipeline computed (never from the simulator): the spatial map's peak
      (``peak_xy``, m, room frame) and the spectrogram's :func:`band_energies`.

    Positions are in the room frame: tried relative to the gripper (the hand's view of a
    grasp), ACT's absolute joint targets generalized worse (0/20 against 1/20 on localization
    with 39 demonstrations).
    """
    obj = jnp.asarray(info["object_pos"], jnp.float32)
    q = jnp.asarray(info["object_quat"], jnp.float32)  # (n, 4) w x y z
    yaw = jnp.arctan2(
        2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2)
    )
    pose = jnp.concatenate([obj, jnp.cos(4 * yaw)[:, None], jnp.sin(4 * yaw)[:, None]], axis=1)
    objects = jnp.zeros((MAX_OBJECTS, OBJECT_DIMS), jnp.float32)
    objects = objects.at[: obj.shape[0]].set(pose).reshape(-1)
    truth = jnp.concatenate(
        [
            jax.nn.one_hot(info["target_object"], 2, dtype=jnp.float32),
            jax.nn.one_hot(info["sound_id"], 2, dtype=jnp.float32),
            jnp.asarray(info["source_pos"], jnp.float32)[:2],
        ]
    )
    heard = jnp.concatenate(
        [
            features["peak_xy"].astype(jnp.float32),
            band_energies(features["spectrogram"].astype(jnp.float32)),
        ]
    )
    return {"objects": objects, "truth": truth, "heard": heard}


def _with_size(audio_config, size: int):
    """The audio config with its map and spectrogram at ``size`` x ``size`` px."""
    return dataclasses.replace(
        audio_config, map_height=size, map_width=size, spec_height=size, spec_width=size
    )


def _window_s(audio_config) -> float:
    return float(audio_config.window_s)


def _sound_table(sources, fs: int, seed: int) -> np.ndarray:
    a = np.asarray(sources.sound_a(fs=fs, seed=seed), np.float32)
    b = np.asarray(sources.sound_b(fs=fs, seed=seed), np.float32)
    n = min(len(a), len(b))
    return np.stack([a[:n], b[:n]])


def state_nbytes(pipeline: Pipeline, key=None) -> int:
    """Bytes of one environment's carried :class:`PipelineState`."""
    key = jax.random.key(0) if key is None else key
    shapes = jax.eval_shape(pipeline.reset, key)
    return int(sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(shapes)))
