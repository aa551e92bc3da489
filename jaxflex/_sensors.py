"""What a rig measures: an encoder on the hub angle, a tachometer, piezoelectric film strain
sensors (README, "The real-time loop").

``Sensors`` maps the plant's state to the measurement vector a sampled controller reads,

    y = [theta_q (rad), theta' + n_tach (rad/s) if a tachometer, v_film,1 + n_1 (V), ...]

* the encoder quantises the hub angle to q = 2 pi / counts; the gradient sees the unquantised
  angle (a straight-through estimator: ``theta + stop_gradient(q round(theta / q) - theta)``),
  and a Kalman filter models it as white noise of variance q^2 / 12;
* the tachometer measures theta' with white noise of standard deviation ``tach_std``;
* a film over [r_s, r_e], bonded on the beam's surface at ``film_z`` from the neutral axis,
  measures its mean bending strain z (w'(r_e) - w'(r_s)) / (r_e - r_s) with
  w'(r) = sum_i phi_i'(r) a_i, times ``film_gain`` [V per unit strain], plus white noise
  ``film_std`` [V]. A film on a PZT patch's footprint is collocated with that patch.

The noise of sample k is drawn from ``fold_in(key, k)``: it depends on the key and the sample
alone. All of it is linear in the state but the quantisation, so ``Sensors.matrix(plant)`` is the
measurement matrix C_y an estimator is built with.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._validation import check_numeric, fmt, is_concrete
from .plant import Model

#: The default film's distance from the neutral axis [m]: half the default section's 20 mm thickness.
DEFAULT_FILM_Z = 0.01


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Sensors:
    """The sensors of a rig (a pytree: noise levels, film positions and the key are leaves).

    Attributes:
        encoder_counts: encoder counts per revolution (static; 0: the exact angle).
        tachometer: whether a tachometer measures theta' (static).
        tach_std: tachometer noise, standard deviation [rad/s] (scalar).
        films: film spans [[r_s, r_e], ...] [m], shape (n_films, 2) (n_films may be 0).
        film_gain: film sensitivity [V per unit strain], shape (n_films,).
        film_std: film noise, standard deviation [V], shape (n_films,).
        film_z: distance of the films from the neutral axis [m] (scalar).
        key_data: ``jax.random.key_data`` of the noise's PRNG key.

    Build it with ``Sensors.create``.
    """

    tach_std: jax.Array
    films: jax.Array
    film_gain: jax.Array
    film_std: jax.Array
    film_z: jax.Array
    key_data: jax.Array
    encoder_counts: int = dataclasses.field(default=0, metadata=dict(static=True))
    tachometer: bool = dataclasses.field(default=True, metadata=dict(static=True))

    @classmethod
    def create(
        cls,
        key: Any = None,
        *,
        encoder_counts: int = 16384,
        tachometer: bool = True,
        tach_std: float = 0.01,
        films: Any = (),
        film_gain: Any = 1e4,
        film_std: Any = 1e-3,
        film_z: float = DEFAULT_FILM_Z,
    ) -> Sensors:
        """Sensors with the real-time defaults: a 16384-count encoder, a tachometer with 0.01 rad/s
        of noise, no film (``films=((0.100, 0.125), (0.150, 0.175))`` puts one on each PZT patch of
        the paper's rig, 1e4 V per unit strain with 1 mV of noise). ``key``: a PRNG key (typed or
        uint32 key data; default ``jax.random.key(0)``)."""
        if isinstance(encoder_counts, bool) or not isinstance(encoder_counts, (int, np.integer)):
            raise ValueError(f"sensors.encoder_counts must be an integer >= 0 (0: exact angle), got {encoder_counts!r}")
        if not 0 <= int(encoder_counts) <= 2**40:
            raise ValueError(f"sensors.encoder_counts must lie in [0, 2**40] (0: exact angle), got {encoder_counts}")
        if not isinstance(tachometer, (bool, np.bool_)):
            raise ValueError(f"sensors.tachometer must be a bool, got {tachometer!r}")
        for name, value in (
            ("tach_std", tach_std),
            ("film_gain", film_gain),
            ("film_std", film_std),
            ("film_z", film_z),
        ):
            check_numeric(f"sensors.{name}", value)
        films = np.zeros((0, 2)) if films is None or np.size(films) == 0 else films
        check_numeric("sensors.films", films)
        films_arr = jnp.asarray(films, dtype=float)
        if films_arr.ndim != 2 or films_arr.shape[1] != 2:
            raise ValueError(f"sensors.films must be spans [[r_s, r_e], ...] [m], shape (n_films, 2), got {fmt(films)}")
        n_f = films_arr.shape[0]
        gain = jnp.broadcast_to(jnp.asarray(film_gain, dtype=float), (n_f,))
        std = jnp.broadcast_to(jnp.asarray(film_std, dtype=float), (n_f,))
        if key is None:
            key = jax.random.key(0)
        data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else jnp.asarray(key)
        sensors = cls(
            tach_std=jnp.asarray(tach_std, dtype=float),
            films=films_arr,
            film_gain=gain,
            film_std=std,
            film_z=jnp.asarray(film_z, dtype=float),
            key_data=data,
            encoder_counts=int(encoder_counts),
            tachometer=bool(tachometer),
        )
        sensors.check()
        return sensors

    def replace(self, **changes: Any) -> Sensors:
        return dataclasses.replace(self, **changes)

    @property
    def n_films(self) -> int:
        return int(jnp.shape(self.films)[-2])

    @property
    def n_measurements(self) -> int:
        return 1 + int(self.tachometer) + self.n_films

    @property
    def quantum(self) -> float:
        """The encoder's quantum 2 pi / counts [rad] (0 for the exact angle)."""
        return 0.0 if self.encoder_counts == 0 else 2.0 * math.pi / self.encoder_counts

    def names(self) -> tuple[str, ...]:
        """The measurement vector's entries, with their units."""
        rate = ("tachometer [rad/s]",) if self.tachometer else ()
        return ("encoder [rad]", *rate, *(f"film {i + 1} [V]" for i in range(self.n_films)))

    def check(self, plant: Model | None = None) -> None:
        """Raise ``ValueError`` naming a sensor setting out of range (concrete values only)."""
        # each field on its own: under vmap over the key (or a noise level) the others are still concrete
        for name in ("tach_std", "film_std"):
            if is_concrete(getattr(self, name)):
                arr = np.asarray(getattr(self, name), dtype=float)
                if not np.all(np.isfinite(arr) & (arr >= 0)):
                    raise ValueError(f"sensors.{name} must be finite and >= 0, got {fmt(arr)}")
        if is_concrete(self.film_gain):
            gain = np.asarray(self.film_gain, dtype=float)
            if not np.all(np.isfinite(gain) & (gain != 0)):
                raise ValueError(f"sensors.film_gain must be finite and non-zero [V per unit strain], got {fmt(gain)}")
        if is_concrete(self.film_z):
            z = float(np.asarray(self.film_z))
            if not (math.isfinite(z) and z > 0):
                raise ValueError(f"sensors.film_z must be finite and > 0 [m], got {fmt(z)}")
        if not is_concrete(self.films):
            return
        films = np.asarray(self.films, dtype=float)
        length = None if plant is None or not is_concrete(plant.length) else float(np.asarray(plant.length))
        for i, (r_s, r_e) in enumerate(films):
            top = length if length is not None else math.inf
            if not (np.isfinite(r_s) and np.isfinite(r_e) and 0.0 <= r_s < r_e <= top):
                where = "" if length is None else f" (L = {length:g} m)"
                raise ValueError(f"sensors.films[{i}] = [{r_s:g}, {r_e:g}] m must satisfy 0 <= r_s < r_e <= L{where}")

    def film_matrix(self, plant: Model) -> jax.Array:
        """Each film's voltage per unit of each modal coordinate [V/m], shape (n_films, n_modes)."""
        if self.n_films == 0:
            return jnp.zeros((0, plant.n_modes), jnp.result_type(plant.A))
        slope = plant.mode_shape(self.films, derivative=1)  # (n_films, 2, n_modes) [1/m]
        span = (self.films[:, 1] - self.films[:, 0])[:, None]
        strain = self.film_z * (slope[:, 1, :] - slope[:, 0, :]) / span  # per unit a_i [1/m]
        return (self.film_gain[:, None] * strain).astype(jnp.result_type(plant.A))

    def matrix(self, plant: Model) -> jax.Array:
        """C_y: the measurement without noise or quantisation, y = C_y x, shape (n_measurements, n_states)."""
        n_x, n_q = plant.n_states, 1 + plant.n_modes  # (n_x: with a motor's current, one more)
        dtype = jnp.result_type(plant.A)
        rows = [jnp.zeros((1, n_x), dtype).at[0, 0].set(1.0)]
        if self.tachometer:
            rows.append(jnp.zeros((1, n_x), dtype).at[0, n_q].set(1.0))
        if self.n_films:
            zeros = jnp.zeros((self.n_films, n_x - 1 - plant.n_modes), dtype)
            rows.append(jnp.concatenate([jnp.zeros((self.n_films, 1), dtype), self.film_matrix(plant), zeros], axis=1))
        return jnp.concatenate(rows, axis=0)

    def noise_std(self, dtype: Any = float) -> jax.Array:
        """Each measurement's noise standard deviation, the encoder's as q / sqrt(12)."""
        parts = [jnp.full((1,), self.quantum / math.sqrt(12.0), dtype)]
        if self.tachometer:
            parts.append(jnp.reshape(self.tach_std, (1,)).astype(dtype))
        parts.append(jnp.asarray(self.film_std, dtype))
        return jnp.concatenate(parts)

    def measure(self, plant: Model, x: jax.Array, k: jax.Array, C_y: jax.Array | None = None) -> jax.Array:
        """The measurement of sample ``k`` at plant state ``x`` (``C_y``: ``matrix(plant)``, if at hand)."""
        dtype = x.dtype
        y = (self.matrix(plant) if C_y is None else C_y) @ x
        if self.encoder_counts:
            q = jnp.asarray(self.quantum, dtype)
            theta = y[0]
            quantised = q * jnp.round(theta / q)
            y = y.at[0].set(theta + jax.lax.stop_gradient(quantised - theta))
        key = jax.random.fold_in(jax.random.wrap_key_data(self.key_data), k)
        std = jnp.concatenate([jnp.zeros((1,), dtype), self.noise_std(dtype)[1:]])
        return y + std * jax.random.normal(key, y.shape, dtype)
