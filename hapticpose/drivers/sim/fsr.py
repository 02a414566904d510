"""FlX-finger pad sensor model: pad hinge deflection → FSR force → 10-bit ADC count.

The FlX pad is a stiff spring hinge on the distal link; its bulge presses an FSR (Interlink 402
class) read through a 4.7 kΩ divider by a 10-bit ADC. The chain, each step a pure function:

1. force on the FSR (N) = preload + transmission × hinge deflection (rad), per finger;
2. FSR conductance follows a power law of the force, G = G_1N · F^β (β < 1: the usual log-log
   straight line of FSR data sheets), with no conduction below the actuation force;
3. divider voltage V/Vcc = R_div / (R_div + R_fsr), ADC = floor(1023 · V/Vcc).

`FlxSensor` adds what makes a real pad hard to read: a play (backlash) operator on the force
(FSR hysteresis), slow baseline drift (creep), ADC noise, per-finger preload and sensitivity
(offsets), the 100 g reference calibration that equalises the two fingers' slopes, and readings
relative to a baseline taken with the hand open (the published data's convention).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Gravity for the 100 g reference weight, m/s².
_G = 9.81
#: ADC full scale (10 bit).
ADC_MAX = 1023


@dataclass(frozen=True)
class FsrConfig:
    """Parameters of the FlX pad + FSR + divider chain (sources in ``assets/README.md``).

    Attributes:
        preload_n: (2,) bulge preload on each FSR with the pad free, N (per-finger offset).
        transmission_n_per_rad: FSR force per radian of pad-hinge deflection, N/rad.
        conductance_1n_s: FSR conductance at 1 N, siemens (1 / 10 kΩ).
        exponent: power-law exponent β of conductance vs force.
        actuation_force_n: below this force the FSR is open (no conduction).
        divider_ohm: the divider resistor, Ω.
        sensitivity_spread: relative std of each finger's FSR conductance (manufacturing spread).
        hysteresis_n: width of the play operator on the force, N.
        drift_n_per_step: std of the per-step random-walk baseline drift (creep), N.
        adc_noise_counts: std of the ADC noise, counts.
        reference_mass_kg: calibration weight (the paper's 100 g).
        contact_spread: relative std (log-normal) of the pad-to-FSR transmission, drawn per
            grasp at each zeroing: where the object seats on the pad changes how hard the bulge
            presses the FSR.
    """

    preload_n: tuple[float, float] = (0.30, 0.42)
    transmission_n_per_rad: float = 11.0
    conductance_1n_s: float = 1.0e-4
    exponent: float = 0.9
    actuation_force_n: float = 0.05
    divider_ohm: float = 4700.0
    sensitivity_spread: float = 0.15
    hysteresis_n: float = 0.02
    drift_n_per_step: float = 0.0015
    adc_noise_counts: float = 1.2
    reference_mass_kg: float = 0.1
    contact_spread: float = 0.35


def fsr_force_n(deflection_rad: np.ndarray, preload_n: np.ndarray,
                transmission_n_per_rad: float) -> np.ndarray:
    """Force on each FSR from the pad-hinge deflection.

    Args:
        deflection_rad: (2,) or (N, 2) pad-hinge angles, rad (positive = pressed).
        preload_n: (2,) per-finger preload, N.
        transmission_n_per_rad: N per rad.

    Returns:
        Same shape as ``deflection_rad``, N (never negative).
    """
    d = np.asarray(deflection_rad, dtype=np.float64)
    return np.maximum(np.asarray(preload_n) + transmission_n_per_rad * np.maximum(d, 0.0), 0.0)


def adc_counts(force_n: np.ndarray, gain: np.ndarray, cfg: FsrConfig) -> np.ndarray:
    """Noise-free ADC reading (float, before quantisation) for FSR forces.

    Monotonic non-decreasing in the force, 0 below the actuation force, below 1023 always.

    Args:
        force_n: (2,) or (N, 2) forces on the FSRs, N.
        gain: (2,) per-finger conductance multipliers (sensitivity spread).
        cfg: the sensor parameters.

    Returns:
        Same shape, ADC counts in [0, 1023).
    """
    f = np.asarray(force_n, dtype=np.float64)
    active = f > cfg.actuation_force_n
    conductance = np.where(active, cfg.conductance_1n_s * np.asarray(gain)
                           * np.power(np.maximum(f, 1e-12), cfg.exponent), 0.0)
    # V/Vcc = R_div / (R_div + 1/G) = G R_div / (G R_div + 1).
    gr = conductance * cfg.divider_ohm
    return ADC_MAX * gr / (gr + 1.0)


def play_operator(previous: np.ndarray, value: np.ndarray, width: float) -> np.ndarray:
    """Backlash/play hysteresis: the output moves only when the input leaves a band around it.

    Args:
        previous: (2,) previous output.
        value: (2,) new input.
        width: half-width of the band (same units as the input).

    Returns:
        (2,) the new output.
    """
    return np.clip(previous, value - width, value + width)


@dataclass
class FlxSensor:
    """Both FlX pads of one hand: stateful (hysteresis, drift, baseline), seeded.

    Args:
        cfg: sensor parameters.
        rng: randomness for this hand (sensitivity spread at construction, then noise and drift).
    """

    cfg: FsrConfig
    rng: np.random.Generator
    gain: np.ndarray = field(init=False)
    calibration_scale: np.ndarray = field(init=False)
    _hyst: np.ndarray = field(init=False)
    _drift: np.ndarray = field(init=False)
    _baseline: np.ndarray = field(init=False)
    _contact: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.gain = np.exp(self.rng.normal(0.0, self.cfg.sensitivity_spread, 2))
        self.calibration_scale = self.reference_calibration()
        self._hyst = np.asarray(self.cfg.preload_n, dtype=np.float64).copy()
        self._drift = np.zeros(2)
        self._baseline = np.zeros(2)
        self._contact = np.ones(2)

    def reference_calibration(self) -> np.ndarray:
        """(2,) scale per finger so a 100 g weight reads what the nominal finger reads.

        The paper's calibration put a 100 g reference on each pad and recorded V_o; here the
        weight is applied on top of each finger's preload, with and without the weight.
        """
        pre = np.asarray(self.cfg.preload_n, dtype=np.float64)
        w = self.cfg.reference_mass_kg * _G
        nominal = adc_counts(pre + w, np.ones(2), self.cfg) - adc_counts(pre, np.ones(2), self.cfg)
        actual = adc_counts(pre + w, self.gain, self.cfg) - adc_counts(pre, self.gain, self.cfg)
        return nominal / actual

    def _force(self, deflection_rad: np.ndarray) -> np.ndarray:
        return fsr_force_n(deflection_rad, np.asarray(self.cfg.preload_n),
                           self.cfg.transmission_n_per_rad * self._contact)

    def raw(self, deflection_rad: np.ndarray) -> np.ndarray:
        """(2,) one raw 10-bit reading (integers as float) for pad deflections (2,), rad.

        Advances the hysteresis, drift and noise state.
        """
        force = self._force(deflection_rad)
        self._hyst = play_operator(self._hyst, force, self.cfg.hysteresis_n)
        self._drift = self._drift + self.rng.normal(0.0, self.cfg.drift_n_per_step, 2)
        counts = adc_counts(np.maximum(self._hyst + self._drift, 0.0), self.gain, self.cfg)
        counts = counts + self.rng.normal(0.0, self.cfg.adc_noise_counts, 2)
        return np.clip(np.floor(counts), 0, ADC_MAX)

    def zero(self, deflection_rad: np.ndarray, samples: int = 5) -> None:
        """Take the baseline: the mean of ``samples`` raw readings (the firmware, hand open).

        Resets the drift: creep restarts from each zeroing.
        """
        self._drift = np.zeros(2)
        if self.cfg.contact_spread > 0.0:
            self._contact = np.exp(self.rng.normal(0.0, self.cfg.contact_spread, 2))
        self._hyst = self._force(deflection_rad)
        self._baseline = np.mean([self.raw(deflection_rad) for _ in range(samples)], axis=0)

    def read(self, deflection_rad: np.ndarray) -> np.ndarray:
        """(2,) calibrated counts relative to the baseline, integers (may be negative)."""
        return np.round((self.raw(deflection_rad) - self._baseline) * self.calibration_scale)
