//! Limited-preview filtered B-splines (LPFBS, the paper's "standard FBF", Eq. 6–16).
//!
//! The command is a B-spline, u = Σ γ_i ψ_i (Eq. 6), so the model output is a combination
//! of the filtered basis functions ψ̃_i = G_pb ψ_i (Eq. 7). The reference is taken in
//! overlapping windows of N_w samples that start every N_p samples (Eq. 10). In window j,
//! coefficients whose basis functions start before the window are *past* (fixed: they
//! shaped inputs already applied); those starting inside the window are *current* and are
//! chosen by least squares to minimise the window's tracking error (Eq. 13–14); only the
//! first N_p inputs are applied (Eq. 15–16), and the next window starts there.
//!
//! The effect of the past on the window (Ψ̃_PC γ_P in Eq. 12–14) is computed exactly: the
//! model's own state carries every input ever applied, and the past basis functions that
//! straddle the window start add their remaining parts — no truncated impulse response.
//!
//! Uniform knots and N_p a multiple of the knot spacing make the current filtered basis the
//! same in every window, so its QR factorisation is computed once ([`FbfBasis`]); the
//! first window, whose current set also holds the functions that straddle t = 0, has its
//! own. Starting conditions follow CONTRACTS §1: the axis is at rest in equilibrium with
//! the first command sample.
//!
//! ```
//! use hfbf_gcode::control::fbs::{FbfBasis, FbfConfig, StandardFbf};
//! use hfbf_gcode::profile::Profile;
//!
//! let profile = Profile::default_profile();
//! let basis = FbfBasis::new(&profile.axes.x.model, profile.sample_time_s, FbfConfig::default());
//! // A 1 mm smooth step after 0.1 s of rest, then rest.
//! let reference: Vec<f64> = (0..600)
//!     .map(|k| 0.5 - 0.5 * (std::f64::consts::PI * ((k as f64 - 100.0) / 100.0).clamp(0.0, 1.0)).cos())
//!     .collect();
//! let u = StandardFbf::new(std::sync::Arc::new(basis)).run(&reference);
//! assert_eq!(u.len(), reference.len());
//! ```
//!
//! # References
//! - Chou, Duan & Okwudire, hybrid FBF paper (shared/paper), Sections III-A, Eq. 6–16.
//! - M. Duan, D. Yoon, C. E. Okwudire, "A limited-preview filtered B-spline approach to
//!   tracking control", Mechatronics 56 (2018) 287–296.

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};

use super::chain::{ModelFilter, SampleShaper};
use crate::model::{DiscreteAxis, FohState};
use crate::num::{LeastSquares, UniformBSpline};
use crate::profile::AxisModel;

/// Choices of the filtered B-spline controllers (paper Section IV defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FbfConfig {
    /// B-spline degree (the paper's "fifth-order"; see docs/CONTROL.md for the choice).
    pub degree: usize,
    /// Knot spacing (samples).
    pub knot_spacing: usize,
    /// Window length N_w (samples).
    pub window: usize,
    /// Batch length N_p (samples applied per window).
    pub batch: usize,
}

impl Default for FbfConfig {
    fn default() -> Self {
        FbfConfig {
            degree: 5,
            knot_spacing: 10,
            window: 200,
            batch: 100,
        }
    }
}

impl FbfConfig {
    fn validate(&self) {
        assert!(
            self.degree >= 1 && self.knot_spacing >= 1,
            "degree and knot spacing ≥ 1"
        );
        assert!(
            self.batch >= 1 && self.window > self.batch,
            "need N_w > N_p ≥ 1"
        );
        assert!(
            self.batch % self.knot_spacing == 0 && self.window % self.knot_spacing == 0,
            "N_p and N_w must be multiples of the knot spacing"
        );
    }
}

/// What the linear model contributes to a window: its filtered basis, its free response to
/// the state at the window start and to the past functions straddling it.
#[derive(Debug, Clone)]
struct ModelBasis {
    axis: DiscreteAxis,
    /// The firmware's shaper ahead of G_pb, when it is left on ([`super::chain`]).
    shaper: Option<SampleShaper>,
    /// Zero-state filtered current basis of a window j ≥ 1: column m starts at m·κ.
    psi_tilde: DMatrix<f64>,
    /// First window: the functions starting at −d·κ, …, N_w − κ, filtered from rest in
    /// equilibrium with each function's value at t = 0 (N_w × (N_w/κ + d)).
    psi_tilde_first: DMatrix<f64>,
    /// Window response (N_w × 3) to the model state at the window start with no input:
    /// columns for y = 1, ẏ = 1, and the last command sample = 1 (of G_pb's input).
    state_response: DMatrix<f64>,
    /// Zero-state filtered past functions that straddle a window start (N_w × d): column
    /// m − 1 is the function starting m·κ before the window.
    straddle_filtered: DMatrix<f64>,
    /// With a shaper: the window response (N_w × (L − 1)) to the commands still in its
    /// history, column j − 1 for u(−j) = 1 (what the shaper still makes of them inside
    /// the window; G_pb's state holds what it made of them before).
    history_response: DMatrix<f64>,
}

impl ModelBasis {
    fn new(
        model: &AxisModel,
        shaper: Option<SampleShaper>,
        ts_s: f64,
        config: &FbfConfig,
        spline: &UniformBSpline,
    ) -> Self {
        let axis = DiscreteAxis::from_model(model, ts_s);
        let chain = |state: FohState, history: f64| ModelFilter::new(&axis, shaper, state, history);
        let kappa = config.knot_spacing as i64;
        let nw = config.window;
        let n_c = nw / config.knot_spacing;
        // Current basis of a later window: zero state, u_{-1} = 0 (lifted convention).
        let mut psi_tilde = DMatrix::zeros(nw, n_c);
        for m in 0..n_c {
            let start = m as i64 * kappa;
            let mut f = chain(FohState::at_rest(0.0), 0.0);
            for k in 0..nw {
                psi_tilde[(k, m)] = f.push(spline.value(start, k as i64));
            }
        }
        // First window: also the d functions straddling t = 0.
        let d = config.degree as i64;
        let n_first = n_c + config.degree;
        let mut psi_tilde_first = DMatrix::zeros(nw, n_first);
        for c in 0..n_first {
            let start = (c as i64 - d) * kappa;
            let v0 = spline.value(start, 0);
            let mut f = chain(FohState::at_rest(v0), v0);
            for k in 0..nw {
                psi_tilde_first[(k, c)] = f.push(spline.value(start, k as i64));
            }
        }
        // Exact decomposition of the past's effect on a window (by linearity of the FOH
        // recursion in its state and inputs): free response of the state + zero-state
        // response of the straddling functions (+ of the shaper's history).
        let unit_states = [
            FohState {
                y_mm: 1.0,
                v_mm_s: 0.0,
                u_mm: 0.0,
            },
            FohState {
                y_mm: 0.0,
                v_mm_s: 1.0,
                u_mm: 0.0,
            },
            FohState {
                y_mm: 0.0,
                v_mm_s: 0.0,
                u_mm: 1.0,
            },
        ];
        let mut state_response = DMatrix::zeros(nw, 3);
        for (c, st) in unit_states.iter().enumerate() {
            let mut f = chain(*st, 0.0);
            for k in 0..nw {
                state_response[(k, c)] = f.push(0.0);
            }
        }
        let mut straddle_filtered = DMatrix::zeros(nw, config.degree);
        for m in 1..=config.degree {
            let start = -(m as i64) * kappa;
            let mut f = chain(FohState::at_rest(0.0), 0.0);
            for k in 0..nw {
                straddle_filtered[(k, m - 1)] = f.push(spline.value(start, k as i64));
            }
        }
        let n_hist = shaper.map_or(0, |s| s.taps().len() - 1);
        let mut history_response = DMatrix::zeros(nw, n_hist);
        if let Some(s) = shaper {
            let taps = s.taps();
            for j in 1..=n_hist {
                // u(−j) = 1 reaches s(k) through tap k + j.
                let mut f = axis.filter(FohState::at_rest(0.0));
                for k in 0..nw {
                    let s_k = taps.get(k + j).copied().unwrap_or(0.0);
                    history_response[(k, j - 1)] = f.push(s_k);
                }
            }
        }
        ModelBasis {
            axis,
            shaper,
            psi_tilde,
            psi_tilde_first,
            state_response,
            straddle_filtered,
            history_response,
        }
    }

    /// The chain at rest in equilibrium with the command `u0_mm`.
    fn at_rest(&self, u0_mm: f64) -> ModelFilter {
        ModelFilter::at_rest(&self.axis, self.shaper, u0_mm)
    }
}

/// Everything about the filtered basis that does not change from window to window.
#[derive(Debug, Clone)]
pub struct FbfBasis {
    config: FbfConfig,
    spline: UniformBSpline,
    /// G_pb's part.
    nominal: ModelBasis,
    /// Least squares of a window j ≥ 1 (Eq. 14) and of the first window.
    ls: LeastSquares,
    ls_first: LeastSquares,
    /// The batch samples of the current functions that reach into the batch of a window
    /// j ≥ 1 (N_p × N_p/κ, unfiltered: column m is the function starting m·κ into the
    /// window). The later current functions start after the batch: of a window's solve only
    /// these N_p/κ coefficients are ever applied (the next window solves the others anew).
    batch_current: DMatrix<f64>,
    /// Their rows of the LPFBS solution operator (Eq. 14), N_p/κ × N_w row-major: row m
    /// times the target r = y_d − Ψ̃_PC γ_P is the m-th current coefficient of the solve.
    /// Column t is the least-squares solve for the unit target at sample t (by the
    /// factorisation, like every other solve).
    applied_rows: Vec<f64>,
}

impl FbfBasis {
    /// Precomputes the filtered basis for an axis model at sample time `ts_s`.
    pub fn new(model: &AxisModel, ts_s: f64, config: FbfConfig) -> FbfBasis {
        FbfBasis::through(model, None, ts_s, config)
    }

    /// [`FbfBasis::new`] through the firmware's shaper left on ahead of the axis
    /// ([`super::chain`]): the controller then tracks a reference delayed by the
    /// shaper's lead ([`SampleShaper::lead_samples`]).
    pub fn with_firmware_shaper(
        model: &AxisModel,
        shaper: SampleShaper,
        ts_s: f64,
        config: FbfConfig,
    ) -> FbfBasis {
        FbfBasis::through(model, Some(shaper), ts_s, config)
    }

    fn through(
        model: &AxisModel,
        shaper: Option<SampleShaper>,
        ts_s: f64,
        config: FbfConfig,
    ) -> FbfBasis {
        config.validate();
        let spline = UniformBSpline::new(config.degree, config.knot_spacing);
        let nominal = ModelBasis::new(model, shaper, ts_s, &config, &spline);
        let ls = LeastSquares::new(&nominal.psi_tilde);
        let kappa = config.knot_spacing as i64;
        let (np, n_a) = (config.batch, config.batch / config.knot_spacing);
        let batch_current =
            DMatrix::from_fn(np, n_a, |k, m| spline.value(m as i64 * kappa, k as i64));
        let nw = config.window;
        let mut applied_rows = vec![0.0; n_a * nw];
        for t in 0..nw {
            let gamma = ls.solve(&DVector::from_fn(nw, |i, _| f64::from(u8::from(i == t))));
            for m in 0..n_a {
                applied_rows[m * nw + t] = gamma[m];
            }
        }
        FbfBasis {
            ls,
            ls_first: LeastSquares::new(&nominal.psi_tilde_first),
            batch_current,
            applied_rows,
            config,
            spline,
            nominal,
        }
    }

    /// The configuration.
    pub fn config(&self) -> FbfConfig {
        self.config
    }

    /// The B-spline basis.
    pub fn spline(&self) -> &UniformBSpline {
        &self.spline
    }

    /// The discretised axis model G_pb.
    pub fn axis(&self) -> &DiscreteAxis {
        &self.nominal.axis
    }

    /// The firmware's shaper the basis is filtered through, if any.
    pub fn firmware_shaper(&self) -> Option<&SampleShaper> {
        self.nominal.shaper.as_ref()
    }

    /// The model chain (shaper, G_pb) at rest in equilibrium with the command `u0_mm`.
    pub fn model_at_rest(&self, u0_mm: f64) -> ModelFilter {
        self.nominal.at_rest(u0_mm)
    }

    /// Zero-state filtered current basis of a window after the first (N_w × N_w/κ).
    pub fn psi_tilde(&self) -> &DMatrix<f64> {
        &self.nominal.psi_tilde
    }

    /// Number of current coefficients in a window after the first.
    pub fn n_current(&self) -> usize {
        self.nominal.psi_tilde.ncols()
    }
}

/// A stretch of a window, samples `from..=to`, where the command must stand still: the
/// firmware runs an extruder-only or z-only move there (a retraction, a layer change),
/// during which x and y do not move whatever was planned for them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hold {
    /// First window sample held.
    pub from: usize,
    /// Last window sample held (inclusive).
    pub to: usize,
    /// The value the command stands at, when the hold began before this window (mm).
    pub value: Option<f64>,
}

/// Weight of a hold row against a tracking row of the window solve (both in mm): a command
/// that moved 1 µm during a hold would cost as much as a 1 mm tracking error at one sample.
/// The firmware holds x/y still there whatever the command does, so the solve must plan
/// for it: settle before, start after.
pub const HOLD_WEIGHT: f64 = 1000.0;

/// B-spline coefficients by basis index b; basis b starts at sample (b − d)·κ, so the
/// first d straddle t = 0.
#[derive(Debug, Clone, Default)]
pub(crate) struct Coefficients {
    gamma: Vec<f64>,
}

impl Coefficients {
    fn set(&mut self, b: usize, v: f64) {
        if b >= self.gamma.len() {
            self.gamma.resize(b + 1, 0.0);
        }
        self.gamma[b] = v;
    }
}

/// Shared receding-horizon machinery of the standard and hybrid controllers: the
/// coefficients, the model state, and the command of each batch.
#[derive(Debug, Clone)]
pub(crate) struct Horizon {
    pub(crate) basis: Arc<FbfBasis>,
    pub(crate) coeffs: Coefficients,
    /// G_pb (behind the firmware's shaper, if any) driven by the applied command (state
    /// after the last applied sample).
    pub(crate) model: ModelFilter,
    /// The model before the last batch was applied, and whether that batch was the first
    /// window's (the model then started at rest at its first sample).
    before_batch: Option<(ModelFilter, bool)>,
    /// Index of the current window (= batches applied so far).
    pub(crate) j: usize,
}

impl Horizon {
    pub(crate) fn new(basis: Arc<FbfBasis>) -> Horizon {
        let model = basis.nominal.at_rest(0.0);
        Horizon {
            basis,
            coeffs: Coefficients::default(),
            model,
            before_batch: None,
            j: 0,
        }
    }

    fn kappa(&self) -> usize {
        self.basis.config.knot_spacing
    }

    /// First sample of the current window.
    pub(crate) fn window_start(&self) -> usize {
        self.j * self.basis.config.batch
    }

    /// Index of the first current basis function of window j ≥ 1.
    fn first_current(&self) -> usize {
        self.window_start() / self.kappa() + self.basis.config.degree
    }

    /// Window j ≥ 1: the model's prediction over the window from everything already fixed
    /// (the state, and the past functions that straddle the window start) — Ψ̃_PC γ_P.
    pub(crate) fn past_effect(&self) -> Vec<f64> {
        let mut out = Vec::new();
        self.past_effect_into(&mut out);
        out
    }

    /// [`Horizon::past_effect`] into `out`.
    pub(crate) fn past_effect_into(&self, out: &mut Vec<f64>) {
        let st = self.model.plant_state();
        let o = &self.basis.nominal.state_response;
        let sf = &self.basis.nominal.straddle_filtered;
        let first = self.first_current();
        let nw = self.basis.config.window;
        // The three state columns in one pass, added in the order successive axpys would.
        let [x0, x1, x2] = [st.y_mm, st.v_mm_s, st.u_mm];
        let (o0, o1, o2) = (o.column(0), o.column(1), o.column(2));
        let (o0, o1, o2) = (
            &o0.as_slice()[..nw],
            &o1.as_slice()[..nw],
            &o2.as_slice()[..nw],
        );
        out.clear();
        out.extend((0..nw).map(|k| 0.0 + x0 * o0[k] + x1 * o1[k] + x2 * o2[k]));
        for m in 1..=self.basis.config.degree.min(first) {
            axpy(
                out,
                self.coeffs.gamma[first - m],
                sf.column(m - 1).as_slice(),
            );
        }
        let hr = &self.basis.nominal.history_response;
        for j in 1..=hr.ncols() {
            if let Some(u) = self.model.past_command(j - 1) {
                axpy(out, u, hr.column(j - 1).as_slice());
            }
        }
    }

    /// The target of a window: y_d − `past` (y_d in the first window).
    fn target(&self, window_ref: &[f64], past: &[f64]) -> Vec<f64> {
        if self.j == 0 {
            window_ref.to_vec()
        } else {
            window_ref.iter().zip(past).map(|(y, p)| y - p).collect()
        }
    }

    /// Stores the solved current coefficients of window j (all of them; the ones past the
    /// batch are provisional and overwritten next window).
    pub(crate) fn store(&mut self, gamma_c: &DVector<f64>) {
        let first = if self.j == 0 { 0 } else { self.first_current() };
        for (c, &g) in gamma_c.iter().enumerate() {
            self.coeffs.set(first + c, g);
        }
    }

    /// The command of the current batch from the coefficients; advances the model and the
    /// window. Returns the N_p command samples.
    pub(crate) fn apply_batch(&mut self, out: &mut Vec<f64>) {
        self.batch_samples(out);
        self.before_batch = Some((self.model, self.j == 0));
        self.advance(out, self.j == 0);
        self.j += 1;
    }

    /// Drives the model with `applied` (from rest at its first sample in a first window).
    fn advance(&mut self, applied: &[f64], first: bool) {
        if first {
            self.model = self.basis.nominal.at_rest(applied[0]);
        }
        for &u in applied {
            self.model.push(u);
        }
    }

    /// The last batch was applied as `applied` instead of as computed (the travel range
    /// gave up part of the compensation): the model carries what was really applied, so
    /// the next windows correct for it.
    pub(crate) fn reapply(&mut self, applied: &[f64]) {
        let Some((before, first)) = self.before_batch else {
            return;
        };
        self.model = before;
        self.advance(applied, first);
    }

    /// The current batch's command from the stored coefficients, without applying it.
    pub(crate) fn batch_samples(&self, out: &mut Vec<f64>) {
        let cfg = self.basis.config;
        let w0 = self.window_start() as i64;
        let kappa = cfg.knot_spacing as i64;
        let d = cfg.degree as i64;
        out.clear();
        out.resize(cfg.batch, 0.0);
        let shape = self.basis.spline.shape();
        // Basis b spans [(b − d)κ, (b + 1)κ): add each one's samples inside the batch.
        let b_lo = (w0 / kappa).max(0) as usize;
        let b_hi = ((w0 + cfg.batch as i64 - 1) / kappa + d) as usize;
        for b in b_lo..=b_hi.min(self.coeffs.gamma.len().saturating_sub(1)) {
            let g = self.coeffs.gamma[b];
            let start = (b as i64 - d) * kappa;
            let k0 = (start - w0).max(0);
            let k1 = (start + shape.len() as i64 - w0).min(cfg.batch as i64);
            for k in k0..k1 {
                out[k as usize] += g * shape[(w0 + k - start) as usize];
            }
        }
    }

    /// LPFBS solve of the current window (Eq. 14); returns γ_C.
    pub(crate) fn solve_standard(&self, window_ref: &[f64]) -> DVector<f64> {
        if self.j == 0 {
            return self
                .basis
                .ls_first
                .solve(&DVector::from_column_slice(window_ref));
        }
        self.solve_standard_given(window_ref, &self.past_effect())
    }

    /// Window j ≥ 1: the largest difference over the current batch between the command of
    /// the current coefficients `gamma_c` and that of the standard solve
    /// ([`Horizon::solve_standard_given`]) for the same window and past's effect `past`,
    /// without solving it: the past functions add the same to both, and the standard
    /// solve's coefficients that reach into the batch are its applied rows times
    /// y_d − `past` (`r` is scratch).
    pub(crate) fn departure_from_standard(
        &self,
        gamma_c: &DVector<f64>,
        window_ref: &[f64],
        past: &[f64],
        r: &mut Vec<f64>,
    ) -> f64 {
        let b = &self.basis;
        r.clear();
        r.extend(window_ref.iter().zip(past).map(|(y, p)| y - p));
        // Coefficient differences, hybrid − standard, of the functions reaching the batch.
        let diff: Vec<f64> = b
            .applied_rows
            .chunks_exact(r.len())
            .zip(gamma_c.iter())
            .map(|(row, g)| g - crate::num::spd::dot(row, r))
            .collect();
        b.batch_current
            .row_iter()
            .map(|s| s.iter().zip(&diff).map(|(s, d)| s * d).sum::<f64>().abs())
            .fold(0.0, f64::max)
    }

    /// [`Horizon::solve_standard`] with the past's effect ([`Horizon::past_effect`])
    /// already computed (not used in the first window).
    pub(crate) fn solve_standard_given(&self, window_ref: &[f64], past: &[f64]) -> DVector<f64> {
        if self.j == 0 {
            return self.solve_standard(window_ref);
        }
        self.basis
            .ls
            .solve(&DVector::from_vec(self.target(window_ref, past)))
    }
}

impl Horizon {
    /// The current functions' values at window sample `k` (into `row`, one per current
    /// coefficient) and the command the past coefficients give there.
    fn command_row(&self, k: usize, row: &mut [f64]) -> f64 {
        let cfg = self.basis.config;
        let (kappa, d) = (cfg.knot_spacing as i64, cfg.degree as i64);
        let spline = &self.basis.spline;
        let k = k as i64;
        if self.j == 0 {
            for (c, v) in row.iter_mut().enumerate() {
                *v = spline.value((c as i64 - d) * kappa, k);
            }
            return 0.0;
        }
        for (m, v) in row.iter_mut().enumerate() {
            *v = spline.value(m as i64 * kappa, k);
        }
        let first = self.first_current();
        (1..=cfg.degree.min(first))
            .map(|m| self.coeffs.gamma[first - m] * spline.value(-(m as i64) * kappa, k))
            .sum()
    }

    /// Rows (×[`HOLD_WEIGHT`]) saying the command stands still over each hold of the
    /// window: at its value when that is known, else each sample equal to the one before.
    pub(crate) fn hold_rows(&self, holds: &[Hold]) -> (DMatrix<f64>, DVector<f64>) {
        let n = if self.j == 0 {
            self.basis.nominal.psi_tilde_first.ncols()
        } else {
            self.basis.nominal.psi_tilde.ncols()
        };
        let nw = self.basis.config.window;
        let mut rows: Vec<(Vec<f64>, f64)> = Vec::new();
        let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
        for h in holds {
            let to = h.to.min(nw - 1);
            match h.value {
                Some(c) => {
                    for k in h.from..=to {
                        let past = self.command_row(k, &mut a);
                        rows.push((a.clone(), c - past));
                    }
                }
                None => {
                    for k in h.from..to {
                        let pa = self.command_row(k, &mut a);
                        let pb = self.command_row(k + 1, &mut b);
                        rows.push((b.iter().zip(&a).map(|(x, y)| x - y).collect(), pa - pb));
                    }
                }
            }
        }
        let mut m = DMatrix::zeros(rows.len(), n);
        let mut r = DVector::zeros(rows.len());
        for (i, (row, rhs)) in rows.into_iter().enumerate() {
            for (c, v) in row.into_iter().enumerate() {
                m[(i, c)] = HOLD_WEIGHT * v;
            }
            r[i] = HOLD_WEIGHT * rhs;
        }
        (m, r)
    }

    /// The LPFBS solve of the current window (Eq. 14) with the command held still over
    /// `holds`: least squares of the tracking rows and the hold rows together. `past` is the
    /// past's effect on the window (ignored in the first window).
    pub(crate) fn solve_standard_holding(
        &self,
        window_ref: &[f64],
        past: &[f64],
        holds: &[Hold],
    ) -> DVector<f64> {
        let psi = if self.j == 0 {
            &self.basis.nominal.psi_tilde_first
        } else {
            &self.basis.nominal.psi_tilde
        };
        let target = self.target(window_ref, past);
        let (rows, rhs) = self.hold_rows(holds);
        solve_stacked(psi, &target, &rows, &rhs)
    }

    /// The largest difference over the current batch between the commands of two sets of
    /// current coefficients; leaves `b` stored.
    pub(crate) fn batch_departure(&mut self, a: &DVector<f64>, b: &DVector<f64>) -> f64 {
        let (mut ua, mut ub) = (Vec::new(), Vec::new());
        self.store(a);
        self.batch_samples(&mut ua);
        self.store(b);
        self.batch_samples(&mut ub);
        ua.iter()
            .zip(&ub)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }
}

/// Ridge added to a rank-deficient stacked solve ([`solve_stacked`]), relative to the
/// mean squared column norm: a current function whose filtered response barely enters
/// the window (through a kept firmware shaper the last ones act after it) stays at rest,
/// where an SVD of every held window would have cost most of the run.
pub const STACKED_RIDGE: f64 = 1e-10;

/// min ‖target − A x‖² + ‖rhs − rows·x‖² (both blocks stacked, one QR; a ridge of
/// [`STACKED_RIDGE`] when they are rank-deficient).
pub(crate) fn solve_stacked(
    a: &DMatrix<f64>,
    target: &[f64],
    rows: &DMatrix<f64>,
    rhs: &DVector<f64>,
) -> DVector<f64> {
    let (n, m) = (a.nrows(), a.ncols());
    let k = rows.nrows();
    let mut stacked = DMatrix::zeros(n + k, m);
    stacked.view_mut((0, 0), (n, m)).copy_from(a);
    stacked.view_mut((n, 0), (k, m)).copy_from(rows);
    let mut b = DVector::zeros(n + k);
    b.as_mut_slice()[..n].copy_from_slice(target);
    b.as_mut_slice()[n..].copy_from_slice(rhs.as_slice());
    if let Some(ls) = LeastSquares::try_qr(&stacked) {
        return ls.solve(&b);
    }
    let mean_sq = stacked.iter().map(|v| v * v).sum::<f64>() / m as f64;
    let lambda = (STACKED_RIDGE * mean_sq).sqrt();
    let mut ridged = DMatrix::zeros(n + k + m, m);
    ridged.view_mut((0, 0), (n + k, m)).copy_from(&stacked);
    for c in 0..m {
        ridged[(n + k + c, c)] = lambda;
    }
    let mut rb = DVector::zeros(n + k + m);
    rb.as_mut_slice()[..n + k].copy_from_slice(b.as_slice());
    LeastSquares::new(&ridged).solve(&rb)
}

/// y += a·x.
#[inline]
pub(crate) fn axpy(y: &mut [f64], a: f64, x: &[f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// The standard FBF (LPFBS) controller for one axis, run in receding horizon.
#[derive(Debug, Clone)]
pub struct StandardFbf {
    h: Horizon,
}

impl StandardFbf {
    /// A controller on a precomputed basis.
    pub fn new(basis: Arc<FbfBasis>) -> StandardFbf {
        StandardFbf {
            h: Horizon::new(basis),
        }
    }

    /// The next batch of N_p command samples, given the reference over the current window
    /// (N_w samples; beyond the end of a trajectory repeat its last value).
    pub fn next_batch(&mut self, window_ref: &[f64], out: &mut Vec<f64>) {
        assert_eq!(
            window_ref.len(),
            self.h.basis.config.window,
            "window reference length"
        );
        let gamma_c = self.h.solve_standard(window_ref);
        self.h.store(&gamma_c);
        self.h.apply_batch(out);
    }

    /// [`StandardFbf::next_batch`] with the command held still over `holds` (window
    /// samples; see [`Hold`]).
    pub fn next_batch_holding(&mut self, window_ref: &[f64], holds: &[Hold], out: &mut Vec<f64>) {
        if holds.is_empty() {
            return self.next_batch(window_ref, out);
        }
        let past = if self.h.j == 0 {
            Vec::new()
        } else {
            self.h.past_effect()
        };
        let gamma_c = self.h.solve_standard_holding(window_ref, &past, holds);
        self.h.store(&gamma_c);
        self.h.apply_batch(out);
    }

    /// Starts a new receding horizon (a new motion chunk from rest): the next batch is a
    /// first window again.
    pub fn restart(&mut self) {
        self.h = Horizon::new(self.h.basis.clone());
    }

    /// Whether the next batch is a chunk's first window.
    pub fn is_first_window(&self) -> bool {
        self.h.j == 0
    }

    /// The last batch was applied as `applied` (see [`Horizon::reapply`]).
    pub fn override_batch(&mut self, applied: &[f64]) {
        self.h.reapply(applied);
    }

    /// Shapes a whole reference (rest at both ends) and returns the command, same length.
    pub fn run(mut self, reference: &[f64]) -> Vec<f64> {
        run_receding(
            reference,
            self.h.basis.config,
            |w, out| self.next_batch(w, out),
            |_| {},
        )
    }
}

/// Full-preview FBF (Eq. 6–9): one least-squares fit of the whole reference by the
/// filtered basis (all coefficients at once), the best any B-spline command with these
/// knots can do on the model. Dense and O(N·n²): for tests and short references.
pub fn full_preview(model: &AxisModel, ts_s: f64, cfg: FbfConfig, reference: &[f64]) -> Vec<f64> {
    let spline = UniformBSpline::new(cfg.degree, cfg.knot_spacing);
    let axis = DiscreteAxis::from_model(model, ts_s);
    let n = reference.len();
    let kappa = cfg.knot_spacing as i64;
    let d = cfg.degree as i64;
    // Basis b starts at (b − d)κ; every one overlapping [0, n).
    let n_basis = (n as i64 / kappa + d + 1) as usize;
    let mut psi_tilde = DMatrix::zeros(n, n_basis);
    for b in 0..n_basis {
        let start = (b as i64 - d) * kappa;
        let mut f = axis.filter_at_rest(spline.value(start, 0));
        for k in 0..n {
            psi_tilde[(k, b)] = f.push(spline.value(start, k as i64));
        }
    }
    let gamma = LeastSquares::new(&psi_tilde).solve(&DVector::from_column_slice(reference));
    (0..n as i64)
        .map(|k| {
            (0..n_basis)
                .map(|b| gamma[b] * spline.value((b as i64 - d) * kappa, k))
                .sum()
        })
        .collect()
}

/// Slides the window over `reference` (padded with its last value), calling `batch` for
/// each batch command and `observe` with it; returns the command, same length.
pub(crate) fn run_receding(
    reference: &[f64],
    cfg: FbfConfig,
    mut batch: impl FnMut(&[f64], &mut Vec<f64>),
    mut observe: impl FnMut(&[f64]),
) -> Vec<f64> {
    let n = reference.len();
    let last = *reference.last().unwrap_or(&0.0);
    let mut u = Vec::with_capacity(n + cfg.batch);
    let mut window = vec![0.0; cfg.window];
    let mut out = Vec::with_capacity(cfg.batch);
    let mut w0 = 0;
    while w0 < n {
        for (k, w) in window.iter_mut().enumerate() {
            *w = reference.get(w0 + k).copied().unwrap_or(last);
        }
        batch(&window, &mut out);
        observe(&out);
        u.extend_from_slice(&out);
        w0 += cfg.batch;
    }
    u.truncate(n);
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_model() -> AxisModel {
        AxisModel {
            mass_kg: 1.0,
            damping_kg_s: 15.7,
            stiffness_kg_s2: 24674.0,
        }
    }

    #[test]
    fn departure_from_the_standard_solve_equals_storing_both_and_sampling_the_batch() {
        for config in [
            FbfConfig::default(),
            FbfConfig {
                batch: 20,
                ..FbfConfig::default()
            },
        ] {
            let basis = Arc::new(FbfBasis::new(&paper_model(), 0.001, config));
            let (np, nw) = (config.batch, config.window);
            let reference: Vec<f64> = (0..nw + 12 * np)
                .map(|k| 20.0 * (k as f64 * 0.013).sin() + (k as f64 * 0.21).cos())
                .collect();
            let mut h = Horizon::new(basis.clone());
            let (mut out, mut r) = (Vec::new(), Vec::new());
            let (mut uh, mut us) = (Vec::new(), Vec::new());
            for j in 0..12 {
                let window = &reference[j * np..j * np + nw];
                if j > 0 {
                    let past = h.past_effect();
                    let gamma_s = h.solve_standard_given(window, &past);
                    // Another set of current coefficients, as a hybrid solve would give.
                    let gamma_h =
                        gamma_s.map_with_location(|i, _, g| g + 0.01 * (i as f64 + 1.0).sin());
                    let departure = h.departure_from_standard(&gamma_h, window, &past, &mut r);
                    h.store(&gamma_h);
                    h.batch_samples(&mut uh);
                    h.store(&gamma_s);
                    h.batch_samples(&mut us);
                    let expected = uh
                        .iter()
                        .zip(&us)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0, f64::max);
                    assert!(expected > 1e-3, "the coefficients differ in the batch");
                    assert!(
                        (departure - expected).abs() <= 1e-12 * (1.0 + expected),
                        "window {j}: {departure} vs {expected}"
                    );
                }
                let gamma = h.solve_standard(window);
                h.store(&gamma);
                h.apply_batch(&mut out);
            }
        }
    }

    #[test]
    fn a_stacked_solve_with_a_column_that_adds_nothing_leaves_it_at_rest() {
        // Column 2 is zero (a function acting only after the window): the ridge keeps it
        // at 0 and solves the others as if it were not there.
        let a = DMatrix::from_fn(40, 3, |i, j| match j {
            0 => (i as f64 * 0.3).sin(),
            1 => (i as f64 * 0.11).cos(),
            _ => 0.0,
        });
        let target: Vec<f64> = (0..40)
            .map(|i| 0.5 * (i as f64 * 0.3).sin() - 2.0 * (i as f64 * 0.11).cos())
            .collect();
        let rows = DMatrix::zeros(0, 3);
        let x = solve_stacked(&a, &target, &rows, &DVector::zeros(0));
        assert!(LeastSquares::try_qr(&a).is_none());
        approx::assert_abs_diff_eq!(x[0], 0.5, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(x[1], -2.0, epsilon = 1e-6);
        approx::assert_abs_diff_eq!(x[2], 0.0, epsilon = 1e-15);
    }

    #[test]
    fn a_constant_is_reproduced_exactly() {
        let basis = Arc::new(FbfBasis::new(&paper_model(), 0.001, FbfConfig::default()));
        let reference = vec![12.5; 1000];
        let u = StandardFbf::new(basis).run(&reference);
        for v in u {
            assert!((v - 12.5).abs() < 1e-9, "{v}");
        }
    }

    #[test]
    fn the_model_follows_a_smooth_reference_closely() {
        let basis = Arc::new(FbfBasis::new(&paper_model(), 0.001, FbfConfig::default()));
        let reference: Vec<f64> = (0..2000)
            .map(|k| {
                let x = ((k as f64 - 300.0) / 400.0).clamp(0.0, 1.0);
                10.0 * (x * x * x * (10.0 - 15.0 * x + 6.0 * x * x))
            })
            .collect();
        let u = StandardFbf::new(basis.clone()).run(&reference);
        let y = basis.axis().filter_from_rest(u[0], &u);
        let max_err = y
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(max_err < 1e-4, "max model error {max_err} mm");
        // The raw command would vibrate: the error without shaping is far larger.
        let y0 = basis.axis().filter_from_rest(reference[0], &reference);
        let max0 = y0
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(max0 > 100.0 * max_err);
    }
}
