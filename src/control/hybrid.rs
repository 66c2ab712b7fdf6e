//! The hybrid FBF controller (paper Section III-B, Eq. 17–28, Appendix Eq. 35–42), and
//! the improvements that beat it.
//!
//! A linear data-driven model G_dd learns the physics model's prediction error
//! e_pb = y − ŷ_pb online (Eq. 2–5): ê_pb(k) = ŵᵀφ(k) with features
//! φ(k) = [1, ŷ_pb(k−q+1 … k), e_pb(k−p … k−1)] (Eq. 4), e_pb measured where it exists and
//! predicted (ê_pb) beyond. Over a window this recursion is a linear map (Eq. 17, built in
//! the Appendix): ŷ_h = L_dd,a ŷ_pb + L_dd,u φ_u (Eq. 21), with ŷ_pb itself linear in the
//! current B-spline coefficients (Eq. 23). Minimising ‖y_d − ŷ_h‖ over the window gives
//! the coefficients (Eq. 25–26); the batch is applied, the printer measured, and ŵ updated
//! by recursive ridge regression (Eq. 27–28).
//!
//! [`HybridConfig::paper`] is the paper's controller. [`HybridConfig::improved`] adds
//! three things aimed at the weaknesses the paper names (docs/CONTROL.md has the measured
//! effect of each):
//! - **physics-informed reference features**: y_d|y_d| and v_d|v_d| (the shapes of
//!   position-dependent stiffness and velocity-squared drag) passed through G_pb. They come
//!   from the reference, known over the whole window, so the window map stays linear;
//! - **short batches** (N_p = 20): the model learns from new conditions five times sooner;
//! - **a measured trust gate instead of a fixed warm-up**: the data-driven correction is
//!   used only while, over the last 100 samples, its predictions (as the controller uses
//!   them, errors predicted through each batch) had at most half the physics model's
//!   error.
//!
//! Structure used for speed (operation counts in docs/CONTROL.md):
//! - L_dd,a is lower-triangular Toeplitz — the data-driven recursion with zero history —
//!   so it is applied as that recursion, never formed;
//! - the current filtered basis functions are shifts of one another, so L_dd,a Ψ̃_C is one
//!   recursion pass whose shifts are its columns, and its normal matrix comes from lagged
//!   correlations of that one response;
//! - [`appendix_l_dd`] builds L_dd exactly as the Appendix does (Eq. 38–42); the tests check
//!   the recursion against it.
//!
//! # References
//! Chou, Duan & Okwudire, hybrid FBF paper (shared/paper), Eq. 2–5, 17–28, 35–42.

use std::sync::Arc;

use nalgebra::{DMatrix, DVector};

use super::fbs::{run_receding, solve_stacked, FbfBasis, FbfConfig, Hold, Horizon};
use crate::model::AxisFilter;
use crate::num::ridge::lagged_products_into;
use crate::num::spd::{factor_spd_in_place, solve_factored, solve_spd_in_place};
use crate::num::{LeastSquares, RecursiveRidge};

/// Which features the data-driven model uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Features {
    /// The paper's φ(k) = [1, ŷ_pb(k−q+1 … k), e_pb(k−p … k−1)] (Eq. 4).
    Paper,
    /// The paper's, plus y_d|y_d| and v_d|v_d| of the reference.
    Reference,
    /// The paper's, plus y_d|y_d| and v_d|v_d| passed through G_pb.
    FilteredReference,
}

/// When the data-driven correction is used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Gate {
    /// After a fixed number of trained batches (the paper: 5).
    Warmup(usize),
    /// While the hybrid model's RMS prediction error over the last `samples` measured
    /// samples (whole batches) is at most `ratio` times the physics model's; the
    /// prediction is the one the controller used (out of sample, errors predicted through
    /// the batch).
    Trust {
        /// Largest accepted error ratio.
        ratio: f64,
        /// How many recent samples decide.
        samples: usize,
    },
}

/// Choices of the hybrid controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HybridConfig {
    /// Number of ŷ_pb lags q.
    pub q: usize,
    /// Number of e_pb lags p.
    pub p: usize,
    /// Ridge factor λ (in the squared units of the features: mm² for ŷ and e).
    pub lambda: f64,
    /// Features of the data-driven model.
    pub features: Features,
    /// When the data-driven correction is used.
    pub gate: Gate,
    /// Sanity guards on the hybrid solve (the paper has none): the gain check
    /// ([`GAIN_TOLERANCE`]) and the departure bound ([`SANITY_FACTOR`]). A batch that fails
    /// them is standard FBF and the trust gate must re-earn trust.
    pub guarded: bool,
    /// Memory of the data-driven model (s): past data are down-weighted by e^(−age/memory)
    /// (exponential forgetting of the ridge's normal equations). `f64::INFINITY` keeps
    /// everything, as the paper's estimator (Eq. 27) does. See [`IMPROVED_MEMORY_S`].
    pub memory_s: f64,
    /// Once the ridge holds [`FULL_RATE_DATA_S`] of data, the weights are solved every
    /// this many trained batches (the training sums take every batch): 1 is the paper's
    /// estimator. Between solves the weights — and so the basis response of the window
    /// solve and its factorisation, which depend on nothing else — stay as they are. See
    /// [`IMPROVED_REFRESH_BATCHES`].
    pub refresh_batches: usize,
}

/// The improved controller's memory (s). With the paper's infinite memory the estimate
/// kept moving for the whole of an 11-hour print: the ridge's largest eigenvalue grew in
/// proportion to the samples (λ ever smaller beside it), and the weight the model put on
/// its own past errors (Σ ŵ_epb) rose from 0.23 after 3 minutes to 0.96 (x) and 0.99 (y)
/// at the end while the physics-informed features lost 20–50× of their weight, so the
/// window recursion on predicted errors (static gain 1/(1 − Σ ŵ_epb)) amplified more and
/// more, until the command went 9.8 mm off the path 7 hours in (docs/CONTROL.md, "Any
/// print length"). With a memory the estimate is a function of the last half hour of the
/// print only: the same after 1 hour as after 11. Half an hour keeps prints shorter than
/// that as they were (10 minutes cost the 36-minute Klipper sample 20 % of its x RMS).
pub const IMPROVED_MEMORY_S: f64 = 1800.0;

/// How often the improved controller solves its ridge weights (trained batches of
/// N_p = 20 samples) once it holds [`FULL_RATE_DATA_S`] of data. Solving them every batch
/// (the paper) costs the ridge's Cholesky and, in the next window solve, the basis
/// response, its normal matrix and that matrix's Cholesky — each batch; a new batch is
/// then at most 20 ms in 60 s (3e-4) of the data, and the weights hardly move between
/// solves: every 10th batch moved no sample's RMS by more than 0.2 % from every 5th. See
/// docs/CONTROL.md ("Weight refresh") for the measured cost in accuracy.
pub const IMPROVED_REFRESH_BATCHES: usize = 10;

/// Until the ridge holds this much data (s of samples, down-weighted by the memory), the
/// weights are solved every batch: early on each batch moves them a lot (solving every
/// 5th batch from the start cost the paper's staircase 11 points of its error reduction).
pub const FULL_RATE_DATA_S: f64 = 60.0;

impl HybridConfig {
    /// The paper's controller (Section IV): q = 4, p = 50, 5 warm-up batches; λ (not given
    /// in the paper) 1e-6 mm², see docs/CONTROL.md for the sensitivity. Use with
    /// [`FbfConfig::default`] (N_w = 200, N_p = 100).
    pub fn paper() -> HybridConfig {
        HybridConfig {
            q: 4,
            p: 50,
            lambda: 1e-6,
            features: Features::Paper,
            gate: Gate::Warmup(5),
            guarded: false,
            memory_s: f64::INFINITY,
            refresh_batches: 1,
        }
    }

    /// The improved controller: filtered reference features, p = 10, λ = 1e-2 mm², the
    /// trust gate (ratio 0.5 over 100 samples). Use with [`HybridConfig::improved_fbf`].
    pub fn improved() -> HybridConfig {
        HybridConfig {
            q: 4,
            p: 10,
            lambda: 1e-2,
            features: Features::FilteredReference,
            gate: Gate::Trust {
                ratio: 0.5,
                samples: 100,
            },
            guarded: true,
            memory_s: IMPROVED_MEMORY_S,
            refresh_batches: IMPROVED_REFRESH_BATCHES,
        }
    }

    /// The B-spline settings of the improved controller: the paper's, with N_p = 20 (the
    /// paper's N_w = 200: a 150-sample window was as accurate on the paper's cases, but
    /// drifted by millimetres over the long rests at the sync points of real prints).
    pub fn improved_fbf() -> FbfConfig {
        FbfConfig {
            batch: 20,
            window: 200,
            ..FbfConfig::default()
        }
    }

    fn n_reference(&self) -> usize {
        match self.features {
            Features::Paper => 0,
            Features::Reference | Features::FilteredReference => REFERENCE_FEATURES,
        }
    }

    /// Length of φ.
    pub fn n_features(&self) -> usize {
        1 + self.q + self.p + self.n_reference()
    }
}

impl Default for HybridConfig {
    fn default() -> Self {
        HybridConfig::paper()
    }
}

/// Reference features per sample.
pub const REFERENCE_FEATURES: usize = 2;

/// The reference features of every sample of `window_ref`, row-major (n × 2):
/// y_d·|y_d|/100 and v_d·|v_d|/10⁴ (scaled to order one at 30 mm and 80 mm/s, which keeps
/// the normal equations well conditioned); `before` is the reference sample preceding the
/// window (for the velocity at its first sample).
pub fn reference_features(window_ref: &[f64], before: f64, ts_s: f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(window_ref.len() * REFERENCE_FEATURES);
    push_reference_features(window_ref, before, ts_s, 0, &mut out);
    out
}

/// [`reference_features`] of samples `from..` of the window, appended to `out`.
fn push_reference_features(
    window_ref: &[f64],
    before: f64,
    ts_s: f64,
    from: usize,
    out: &mut Vec<f64>,
) {
    let n = window_ref.len();
    for k in from..n {
        let y = window_ref[k];
        let prev = if k == 0 { before } else { window_ref[k - 1] };
        let v = if k + 1 < n {
            (window_ref[k + 1] - prev) / (2.0 * ts_s)
        } else {
            (y - prev) / ts_s
        };
        out.push(y * y.abs() / 100.0);
        out.push(v * v.abs() / 1e4);
    }
}

/// The filtered reference features of the last window, reused where the next one overlaps
/// it: a sample's features and the filters' state through it do not change as the window
/// slides by a batch, except from the last window's last sample on (its velocity was
/// one-sided). Bit for bit what filtering the whole window again gives.
#[derive(Debug, Clone, Default)]
struct FeatureCache {
    /// The last window's reference and filtered features.
    window_ref: Vec<f64>,
    rf: Vec<f64>,
    /// The filters' states after sample (m + 1)·N_p − 1 of that window, m = 0, 1, …
    at_batch_ends: Vec<[AxisFilter; REFERENCE_FEATURES]>,
    /// The filters' states after its second-last sample.
    second_last: Option<[AxisFilter; REFERENCE_FEATURES]>,
}

/// The weights ŵ = [ŵ_bias, ŵ_ypb (q), ŵ_epb (p), reference weights] (Eq. 36).
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    /// ŵ_bias.
    pub bias: f64,
    /// Weights of ŷ_pb(k−q+1), …, ŷ_pb(k).
    pub ypb: Vec<f64>,
    /// Weights of e_pb(k−p), …, e_pb(k−1).
    pub epb: Vec<f64>,
    /// Weights of the reference features (empty for the paper's features).
    pub reference: Vec<f64>,
}

impl Weights {
    /// Overwrites the weights from the solution vector [bias, ŷ_pb…, e_pb…, reference…]
    /// (the same layout as [`Weights::from_vector`]).
    fn set_from_slice(&mut self, w: &[f64]) {
        let (q, p) = (self.ypb.len(), self.epb.len());
        self.bias = w[0];
        self.ypb.copy_from_slice(&w[1..1 + q]);
        self.epb.copy_from_slice(&w[1 + q..1 + q + p]);
        self.reference.copy_from_slice(&w[1 + q + p..]);
    }

    fn from_vector(w: &DVector<f64>, q: usize, p: usize) -> Weights {
        Weights {
            bias: w[0],
            ypb: w.rows(1, q).iter().copied().collect(),
            epb: w.rows(1 + q, p).iter().copied().collect(),
            reference: w
                .rows(1 + q + p, w.len() - 1 - q - p)
                .iter()
                .copied()
                .collect(),
        }
    }

    /// ŷ_h over a window (Eq. 3 applied recursively, the map of Eq. 17): `v` is ŷ_pb on the
    /// window, `ypb_hist` the q − 1 values before it, `e_hist` the p measured errors before
    /// it, `ref_features` the window's reference features (n × 2) when the model has them.
    /// With `affine = false` the bias and reference terms are left out: with zero
    /// histories that is the alterable part L_dd,a v.
    pub fn window_response(
        &self,
        v: &[f64],
        ypb_hist: &[f64],
        e_hist: &[f64],
        ref_features: &[f64],
        affine: bool,
        out: &mut Vec<f64>,
    ) {
        let input = WindowInput {
            v,
            ypb_hist,
            e_hist,
            ref_features,
            affine,
        };
        self.window_response_with(&input, out, &mut ResponseScratch::default());
    }

    /// [`Weights::window_response`] with reused buffers.
    fn window_response_with(&self, w: &WindowInput, out: &mut Vec<f64>, s: &mut ResponseScratch) {
        self.known_terms(w, out, &mut s.y);
        let e = &mut s.e1;
        e.clear();
        e.extend(w.e_hist.iter().map(|&x| [x]));
        let known = &mut s.k1;
        known.clear();
        known.extend(out.iter().map(|&x| [x]));
        error_recursion(&self.epb, e, known);
        for ((o, k), &vk) in out.iter_mut().zip(known.iter()).zip(w.v) {
            *o = vk + k[0];
        }
    }

    /// Two window responses at once, each exactly [`Weights::window_response`] of its
    /// input: the two recursions step together, two to a vector register (the solve needs
    /// the free response and the basis response of every window).
    pub fn window_response_pair(
        &self,
        a: &WindowInput,
        b: &WindowInput,
        out_a: &mut Vec<f64>,
        out_b: &mut Vec<f64>,
    ) {
        self.window_response_pair_with(a, b, out_a, out_b, &mut ResponseScratch::default());
    }

    /// [`Weights::window_response_pair`] with reused buffers.
    fn window_response_pair_with(
        &self,
        a: &WindowInput,
        b: &WindowInput,
        out_a: &mut Vec<f64>,
        out_b: &mut Vec<f64>,
        s: &mut ResponseScratch,
    ) {
        assert_eq!(a.v.len(), b.v.len(), "windows of the same length");
        self.known_terms(a, out_a, &mut s.y);
        self.known_terms(b, out_b, &mut s.y);
        let e = &mut s.e2;
        e.clear();
        e.extend(a.e_hist.iter().zip(b.e_hist).map(|(&x, &y)| [x, y]));
        let known = &mut s.k2;
        known.clear();
        known.extend(out_a.iter().zip(&*out_b).map(|(&x, &y)| [x, y]));
        error_recursion(&self.epb, e, known);
        for (k, s) in known.iter().enumerate() {
            out_a[k] = a.v[k] + s[0];
            out_b[k] = b.v[k] + s[1];
        }
    }

    /// The known part of ê over the window into `out`: the bias, ŷ_pb and reference terms
    /// (a FIR filter: the whole window is known, so vectorisable passes); `y` is scratch.
    fn known_terms(&self, w: &WindowInput, out: &mut Vec<f64>, y: &mut Vec<f64>) {
        let q = self.ypb.len();
        debug_assert_eq!(w.ypb_hist.len(), q - 1);
        debug_assert_eq!(w.e_hist.len(), self.epb.len());
        let n = w.v.len();
        // ŷ over [−(q−1), n): history, then the window.
        y.clear();
        y.extend_from_slice(w.ypb_hist);
        y.extend_from_slice(w.v);
        let init = if w.affine { self.bias } else { 0.0 };
        out.clear();
        if let &[w0, w1, w2, w3] = self.ypb.as_slice() {
            // q = 4 (both controllers): the four lags in one pass, added in the order of
            // the general loop below.
            let y = &y[..n + 3];
            out.extend(
                (0..n).map(|k| init + w0 * y[k] + w1 * y[k + 1] + w2 * y[k + 2] + w3 * y[k + 3]),
            );
        } else {
            out.resize(n, init);
            for (i, &wy) in self.ypb.iter().enumerate() {
                for (kn, yv) in out.iter_mut().zip(&y[i..i + n]) {
                    *kn += wy * yv;
                }
            }
        }
        if w.affine && !self.reference.is_empty() {
            let (r0, r1) = (self.reference[0], self.reference[1]);
            for (kn, r) in out
                .iter_mut()
                .zip(w.ref_features.chunks_exact(REFERENCE_FEATURES))
            {
                *kn += r0 * r[0] + r1 * r[1];
            }
        }
    }
}

/// Buffers of the window responses, kept between batches.
#[derive(Debug, Clone, Default)]
struct ResponseScratch {
    y: Vec<f64>,
    e1: Vec<[f64; 1]>,
    k1: Vec<[f64; 1]>,
    e2: Vec<[f64; 2]>,
    k2: Vec<[f64; 2]>,
}

/// What the window solve takes from the weights alone: the basis response h (L_dd,a
/// applied to the first current column), whether it passes the gain check, and the
/// Cholesky factor of the shifted normal matrix MᵀM made from it.
#[derive(Debug, Clone, Default)]
struct BasisSolve {
    /// The weight solve these were made for (none yet).
    version: Option<u64>,
    h: Vec<f64>,
    within: bool,
    /// Whether MᵀM was numerically positive definite (else the solve is QR of M).
    factored: bool,
    factor: Vec<f64>,
    inv: Vec<f64>,
    /// Window solves made with these so far.
    uses: u64,
    /// From the second solve with the same weights on: the rows of the solution operator
    /// (MᵀM)⁻¹Mᵀ for the N_p/κ coefficients the batch applies, n_a × N_w row-major (by
    /// solves with the factor, as every other solve here).
    applied: Vec<f64>,
}

impl BasisSolve {
    /// Fills `applied` from the factor: row a is Mᵀ·z_a = Σ_c z_a[c]·h(t − cκ) with
    /// MᵀM z_a = e_a (MᵀM is symmetric, so row a of its inverse is z_a).
    fn build_applied(&mut self, kappa: usize, m: usize, n_a: usize) {
        let n = self.h.len();
        self.applied.clear();
        self.applied.resize(n_a * n, 0.0);
        let mut z = vec![0.0; m];
        for a in 0..n_a {
            z.fill(0.0);
            z[a] = 1.0;
            solve_factored(&self.factor, &self.inv, &mut z);
            let row = &mut self.applied[a * n..(a + 1) * n];
            for (c, &zc) in z.iter().enumerate() {
                let lag = c * kappa;
                if lag < n {
                    for (x, hv) in row[lag..].iter_mut().zip(&self.h) {
                        *x += zc * hv;
                    }
                }
            }
        }
    }
}

/// Buffers of one batch's solve, kept between batches.
#[derive(Debug, Clone, Default)]
struct SolveScratch {
    past: Vec<f64>,
    free: Vec<f64>,
    basis: BasisSolve,
    r: Vec<f64>,
    pred: Vec<f64>,
    zeros: Vec<f64>,
    resp: ResponseScratch,
}

/// What [`Weights::window_response`] runs on (see there).
#[derive(Debug, Clone, Copy)]
pub struct WindowInput<'a> {
    /// ŷ_pb over the window.
    pub v: &'a [f64],
    /// The q − 1 values of ŷ_pb before it.
    pub ypb_hist: &'a [f64],
    /// The p measured errors before it.
    pub e_hist: &'a [f64],
    /// The window's reference features (n × 2), when the model has them.
    pub ref_features: &'a [f64],
    /// With the bias and reference terms.
    pub affine: bool,
}

/// The e_pb recursion of `L` windows at once (lane l of every element is window l):
/// ê(k) = known(k) + Σ ŵ_epb e(k−p … k−1), e measured before the window (`e` holds those
/// p values) and predicted (ê) in it; `known` becomes ê. The term of e(k−1), computed the
/// step before, is added last: the rest of the sum does not wait for it, so the chain from
/// one step to the next is one multiply and one add. Each lane's arithmetic is the same
/// whatever `L`.
#[inline(always)]
fn error_recursion<const L: usize>(we: &[f64], e: &mut Vec<[f64; L]>, known: &mut [[f64; L]]) {
    // The improved controller's p = 10 and the paper's p = 50 with the lag count fixed at
    // compile time (the loops unroll, the history is a fixed-size array): the same
    // arithmetic in the same order (test), 4 % of a whole hybrid job on benchy-arcs.
    match we.len() {
        10 => error_recursion_fixed::<L, 10>(we, e, known),
        50 => error_recursion_fixed::<L, 50>(we, e, known),
        _ => error_recursion_any(we, e, known),
    }
}

#[inline(always)]
fn error_recursion_fixed<const L: usize, const P: usize>(
    we: &[f64],
    e: &mut Vec<[f64; L]>,
    known: &mut [[f64; L]],
) {
    let we: &[f64; P] = we.try_into().expect("P weights");
    let newest = we[P - 1];
    let chunks = (P - 1) / 4;
    let base = e.len() - P;
    e.reserve(known.len());
    for (t, kn) in known.iter_mut().enumerate() {
        let hist: &[[f64; L]; P] = e[base + t..base + t + P].try_into().expect("P values");
        let mut acc = [[0.0f64; L]; 4];
        for c in 0..chunks {
            for j in 0..4 {
                for l in 0..L {
                    acc[j][l] += we[4 * c + j] * hist[4 * c + j][l];
                }
            }
        }
        let mut tail = [0.0f64; L];
        for i in 4 * chunks..P - 1 {
            for l in 0..L {
                tail[l] += we[i] * hist[i][l];
            }
        }
        let s = recursion_step(&acc, &tail, kn, newest, &hist[P - 1]);
        e.push(s);
        *kn = s;
    }
}

/// ê(k) of one step of [`error_recursion`] from its four partial sums, the tail and the
/// newest term.
#[inline(always)]
fn recursion_step<const L: usize>(
    acc: &[[f64; L]; 4],
    tail: &[f64; L],
    known: &[f64; L],
    newest: f64,
    last: &[f64; L],
) -> [f64; L] {
    let mut s = [0.0f64; L];
    for l in 0..L {
        let o = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]) + tail[l];
        s[l] = (known[l] + o) + newest * last[l];
    }
    s
}

#[inline(always)]
fn error_recursion_any<const L: usize>(we: &[f64], e: &mut Vec<[f64; L]>, known: &mut [[f64; L]]) {
    let p = we.len();
    let (older, newest) = we.split_at(p - 1);
    let newest = newest[0];
    let chunks = older.len() / 4;
    for kn in known.iter_mut() {
        let k = e.len() - p;
        let hist = &e[k..k + p - 1];
        let mut acc = [[0.0f64; L]; 4];
        for (wc, hc) in older.chunks_exact(4).zip(hist.chunks_exact(4)) {
            for j in 0..4 {
                for l in 0..L {
                    acc[j][l] += wc[j] * hc[j][l];
                }
            }
        }
        let mut tail = [0.0f64; L];
        for (w, h) in older[4 * chunks..].iter().zip(&hist[4 * chunks..]) {
            for l in 0..L {
                tail[l] += w * h[l];
            }
        }
        let s = recursion_step(&acc, &tail, kn, newest, &e[k + p - 1]);
        e.push(s);
        *kn = s;
    }
}

/// L_dd of the Appendix (Eq. 38–42): the N_w × (N_w + q + p) matrix mapping
/// [1, ŷ_pb(k−q+1 … k−1), ŷ_pb(k … k+N_w−1), e_pb(k−p … k−1)] (Eq. 39) to ŷ_h over the
/// window. Built literally (K_dd, then Eq. 41 row by row in sequence, then Eq. 42); used to
/// check the recursion, too slow for the control loop.
#[allow(non_snake_case)]
pub fn appendix_l_dd(w: &Weights, nw: usize) -> DMatrix<f64> {
    let q = w.ypb.len();
    let p = w.epb.len();
    // K_dd: N_w × (2 N_w + p + q − 1), Eq. 38 (1-based in the paper, 0-based here).
    let mut K = DMatrix::zeros(nw, 2 * nw + p + q - 1);
    for i in 0..nw {
        K[(i, 0)] = w.bias;
        for (c, &wy) in w.ypb.iter().enumerate() {
            K[(i, i + 1 + c)] = wy;
        }
        for (c, &we) in w.epb.iter().enumerate() {
            K[(i, i + nw + q + c)] = we;
        }
    }
    // Eq. 40: the first N_w + q + p columns.
    let n_ind = nw + q + p;
    let mut L = K.columns(0, n_ind).into_owned();
    // Eq. 41: substitute ê_pb(k + j − 1) (column j + N_w + q + p − 1, 0-based) by row j of L,
    // for j = 1 … N_w − 1, in sequence.
    for j in 1..nw {
        let col = K.column(j - 1 + n_ind).into_owned();
        let row = L.row(j - 1).into_owned();
        L += col * row;
    }
    // Eq. 42: ŷ_h = ŷ_pb + ê_pb.
    for k in 0..nw {
        L[(k, k + q)] += 1.0;
    }
    L
}

/// Per-batch diagnostics.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BatchStats {
    /// Whether the data-driven model shaped this batch.
    pub hybrid: bool,
    /// RMS of e_pb over the batch, once measured (mm).
    pub physics_error_rms_mm: f64,
    /// RMS error of the hybrid model's prediction of the batch (mm), with the weights in
    /// force when it was planned (NaN before the model exists).
    pub hybrid_error_rms_mm: f64,
}

/// The hybrid FBF controller for one axis.
#[derive(Debug, Clone)]
pub struct HybridFbf {
    h: Horizon,
    /// The physics model before the last batch, and whether it was a first window.
    h_before: Option<(crate::control::chain::ModelFilter, bool)>,
    cfg: HybridConfig,
    ridge: RecursiveRidge,
    weights: Option<Weights>,
    /// ŷ_pb of the last q − 1 applied samples and e_pb of the last p.
    ypb_tail: Vec<f64>,
    e_tail: Vec<f64>,
    /// ŷ_pb and reference features of the batch just applied (awaiting measurement).
    pending_ypb: Vec<f64>,
    pending_rf: Vec<f64>,
    /// The reference sample before the current window.
    ref_before: Option<f64>,
    /// G_pb filters of the reference features (state after the last applied sample).
    rf_filters: Option<[AxisFilter; REFERENCE_FEATURES]>,
    rf_cache: FeatureCache,
    train_scratch: TrainScratch,
    solve_scratch: SolveScratch,
    /// Counts the weight solves (what the cached basis solve was made for).
    weights_version: u64,
    /// Data in the ridge (s of samples, down-weighted like the sums).
    data_s: f64,
    batches_trained: usize,
    trusted: bool,
    /// (hybrid, physics) squared prediction errors of recent batches, for the trust gate.
    gate_history: Vec<(f64, f64)>,
    stats: Vec<BatchStats>,
    /// Training from a recording (before shaping), when used.
    pre: Option<Box<Pretrain>>,
    /// The data-driven model no longer learns (measurements are its own predictions).
    frozen: bool,
    /// Recent largest |e_pb| (mm), decaying by half per second.
    recent_error_mm: f64,
    /// Batches where the sanity bound replaced the hybrid command by the standard one.
    fallbacks: u64,
}

/// The hybrid command may depart from the standard FBF command by at most this many times
/// the recent largest |e_pb|, plus [`SANITY_MARGIN_MM`].
pub const SANITY_FACTOR: f64 = 2.0;
/// See [`SANITY_FACTOR`] (mm).
pub const SANITY_MARGIN_MM: f64 = 0.05;
/// Largest relative difference between the learnt model's and the physics model's
/// response to a basis function that the hybrid solve accepts, over the window (the
/// shape), and in its sum (the static gain: a command moves the axis by as much as G_pb
/// says once it has settled, [`STATIC_GAIN_TOLERANCE`]).
pub const GAIN_TOLERANCE: f64 = 0.7;
/// The shape tolerance for a learnt model that agrees with G_pb's static gain within
/// [`STATIC_GAIN_AGREES`]: a printer whose mode sits a few percent off G_pb's rings out of
/// phase with it over the window, by 0.3–0.6 of the response at 5 % on the paper printer
/// and 0.6–0.75 on the K1 Max (more periods in a window), up to the response's own size.
/// A model that also disagrees on the static gain is held to [`GAIN_TOLERANCE`] (on the
/// paper printer at 5 % low, one accepted at 0.71 shape and 15 % static gain made the
/// command leave the path).
pub const MODE_SHIFT_TOLERANCE: f64 = 1.0;
/// See [`MODE_SHIFT_TOLERANCE`].
pub const STATIC_GAIN_AGREES: f64 = 0.1;
/// See [`GAIN_TOLERANCE`].
pub const STATIC_GAIN_TOLERANCE: f64 = 0.3;

/// A measured batch of a recording.
#[derive(Debug, Clone, Copy)]
pub enum Measured<'a> {
    /// Positions (mm).
    Position(&'a [f64]),
    /// Accelerations (mm/s²): e_pb is observed only through its second derivative, so only
    /// its dynamic part is learnt (static offsets are invisible to an accelerometer).
    Acceleration(&'a [f64]),
}

/// State of training from a recording.
#[derive(Debug, Clone)]
struct Pretrain {
    filter: crate::control::chain::ModelFilter,
    rf_filters: Option<[AxisFilter; REFERENCE_FEATURES]>,
    ref_before: Option<f64>,
    ypb_tail: Vec<f64>,
    e_tail: Vec<f64>,
    /// Last two ŷ_pb values (for its second difference) and the leaky double integrator
    /// of the acceleration residual (velocity, position).
    ypb_prev: [f64; 2],
    started: bool,
    int_v: f64,
    int_e: f64,
}

/// Time constant of the leaky integrators that turn an acceleration residual into a
/// position error (s): components slower than ≈ 1/(2π·0.1 s) ≈ 1.6 Hz are not recovered.
pub const ACC_HIGHPASS_TAU_S: f64 = 0.1;

impl HybridFbf {
    /// A controller on a precomputed basis.
    pub fn new(basis: Arc<FbfBasis>, cfg: HybridConfig) -> HybridFbf {
        assert!(cfg.q >= 1 && cfg.p >= 1, "q and p must be at least 1");
        HybridFbf {
            h: Horizon::new(basis),
            h_before: None,
            ridge: RecursiveRidge::new(cfg.n_features(), cfg.lambda),
            cfg,
            weights: None,
            ypb_tail: Vec::new(),
            e_tail: vec![0.0; cfg.p],
            pending_ypb: Vec::new(),
            pending_rf: Vec::new(),
            ref_before: None,
            rf_filters: None,
            rf_cache: FeatureCache::default(),
            train_scratch: TrainScratch::default(),
            solve_scratch: SolveScratch::default(),
            weights_version: 0,
            data_s: 0.0,
            batches_trained: 0,
            trusted: false,
            gate_history: Vec::new(),
            stats: Vec::new(),
            pre: None,
            frozen: false,
            recent_error_mm: 0.0,
            fallbacks: 0,
        }
    }

    /// Whether the next batch is a chunk's first window.
    pub fn is_first_window(&self) -> bool {
        self.h.j == 0
    }

    /// Batches in which the sanity bound fell back to the standard command.
    pub fn fallbacks(&self) -> u64 {
        self.fallbacks
    }

    /// Trains the data-driven model on one batch of a recorded run: the commanded
    /// positions and what was measured (Eq. 27 with measured e_pb = y − ŷ_pb, ŷ_pb the
    /// physics model's response to the recorded command). Call batch after batch, in
    /// order, before shaping; the trust gate is updated as in the loop.
    pub fn pretrain(&mut self, command: &[f64], measured: Measured) {
        let n = command.len();
        if n == 0 {
            return;
        }
        let (q, p) = (self.cfg.q, self.cfg.p);
        let axis = *self.h.basis.axis();
        let ts = axis.ts_s();
        let mut pre = self.pre.take().unwrap_or_else(|| {
            Box::new(Pretrain {
                filter: self.h.basis.model_at_rest(command[0]),
                rf_filters: None,
                ref_before: None,
                ypb_tail: Vec::new(),
                e_tail: vec![0.0; p],
                ypb_prev: [command[0]; 2],
                started: false,
                int_v: 0.0,
                int_e: 0.0,
            })
        });
        let ypb: Vec<f64> = command.iter().map(|&u| pre.filter.push(u)).collect();
        if pre.ypb_tail.is_empty() {
            pre.ypb_tail = vec![ypb[0]; q - 1];
        }
        let e: Vec<f64> = match measured {
            Measured::Position(y) => y.iter().zip(&ypb).map(|(y, yp)| y - yp).collect(),
            Measured::Acceleration(acc) => {
                // ë_pb = ÿ − d²ŷ_pb/dt² (second difference, centred one sample back), then
                // a leaky double integral: the dynamic part of e_pb.
                let mut out = Vec::with_capacity(n);
                for (k, &a) in acc.iter().enumerate() {
                    let [y2, y1] = pre.ypb_prev;
                    let y0 = ypb[k];
                    let acc_pb = if pre.started {
                        (y0 - 2.0 * y1 + y2) / (ts * ts)
                    } else {
                        0.0
                    };
                    pre.started = true;
                    pre.ypb_prev = [y1, y0];
                    let ddot_e = a - acc_pb;
                    pre.int_v += ts * (ddot_e - pre.int_v / ACC_HIGHPASS_TAU_S);
                    pre.int_e += ts * (pre.int_v - pre.int_e / ACC_HIGHPASS_TAU_S);
                    out.push(pre.int_e);
                }
                out
            }
        };
        self.note_error(&e);
        let rf = if self.cfg.features == Features::Paper {
            Vec::new()
        } else {
            let before = pre.ref_before.unwrap_or(command[0]);
            let mut rf = reference_features(command, before, ts);
            if self.cfg.features == Features::FilteredReference {
                let filters = pre
                    .rf_filters
                    .get_or_insert_with(|| std::array::from_fn(|i| axis.filter_at_rest(rf[i])));
                for (i, f) in filters.iter_mut().enumerate() {
                    for k in 0..n {
                        let x = &mut rf[k * REFERENCE_FEATURES + i];
                        *x = f.push(*x);
                    }
                }
            }
            rf
        };
        pre.ref_before = command.last().copied();
        // The gate, as in the loop: how did the model in force predict this batch?
        let sq_phys: f64 = e.iter().map(|x| x * x).sum();
        if let (Some(w), Gate::Trust { ratio, samples }) = (&self.weights, self.cfg.gate) {
            let mut pred = Vec::with_capacity(n);
            w.window_response(&ypb, &pre.ypb_tail, &pre.e_tail, &rf, true, &mut pred);
            let sq_hyb: f64 = pred
                .iter()
                .zip(&ypb)
                .zip(&e)
                .map(|((yh, yp), e)| (yp + e - yh).powi(2))
                .sum();
            self.update_gate(sq_hyb, sq_phys, n, ratio, samples);
        }
        let (mut yt, mut et) = (
            std::mem::take(&mut pre.ypb_tail),
            std::mem::take(&mut pre.e_tail),
        );
        self.train(&mut yt, &mut et, &ypb, &e, &rf, true);
        (pre.ypb_tail, pre.e_tail) = (yt, et);
        self.pre = Some(pre);
    }

    /// Updates the recent largest |e_pb| (halving per second of samples).
    fn note_error(&mut self, e: &[f64]) {
        let decay = 0.5f64.powf(e.len() as f64 * self.h.basis.axis().ts_s());
        let m = e.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        self.recent_error_mm = (self.recent_error_mm * decay).max(m);
    }

    /// One step of the trust gate (the data-driven model is used only while, over the last
    /// `samples` samples, its squared prediction error is at most ratio² times the physics
    /// model's).
    fn update_gate(&mut self, sq_hyb: f64, sq_phys: f64, n: usize, ratio: f64, samples: usize) {
        let keep = samples.div_ceil(n).max(1);
        self.gate_history.push((sq_hyb, sq_phys));
        if self.gate_history.len() > keep {
            self.gate_history.remove(0);
        }
        let (h, ph) = self
            .gate_history
            .iter()
            .fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
        self.trusted = h <= ratio * ratio * ph;
    }

    /// Training (Eq. 27): φ(k) = [1, ŷ_pb(k−q+1 … k), e_pb(k−p … k−1), reference features],
    /// target e_pb(k); the batch's Σφφᵀ and Σφe_pb come from lagged products. `ypb_tail`
    /// and `e_tail` hold the q − 1 and p values before the batch and are advanced past it.
    fn train(
        &mut self,
        ypb_tail: &mut Vec<f64>,
        e_tail: &mut Vec<f64>,
        ypb: &[f64],
        e: &[f64],
        rf: &[f64],
        learn: bool,
    ) {
        let (q, p) = (self.cfg.q, self.cfg.p);
        let mut ylag = std::mem::take(ypb_tail);
        ylag.extend_from_slice(ypb);
        let mut elag = std::mem::take(e_tail);
        elag.extend_from_slice(e);
        if learn {
            let batch_s = e.len() as f64 * self.h.basis.axis().ts_s();
            // Exponential forgetting: the data so far lose e^(−n Ts / memory).
            let rho = if self.cfg.memory_s.is_finite() {
                (-batch_s / self.cfg.memory_s).exp()
            } else {
                1.0
            };
            self.data_s = self.data_s * rho + batch_s;
            let t = &mut self.train_scratch;
            batch_sums_into(&ylag, &elag, rf, q, p, self.cfg.n_reference(), e.len(), t);
            self.ridge
                .forget_and_add_sums(rho, &t.g, &t.b, e.len() as u64);
            self.batches_trained += 1;
            let due = self.weights.is_none()
                || self.data_s < FULL_RATE_DATA_S
                || self.batches_trained % self.cfg.refresh_batches.max(1) == 0;
            if due && self.ridge.solve_into(&mut t.factor, &mut t.w) {
                self.weights_version += 1;
                match &mut self.weights {
                    Some(w) => w.set_from_slice(&t.w),
                    None => {
                        self.weights = Some(Weights::from_vector(
                            &DVector::from_column_slice(&t.w),
                            q,
                            p,
                        ))
                    }
                }
            }
        }
        ylag.drain(..ylag.len() - (q - 1));
        elag.drain(..elag.len() - p);
        (*ypb_tail, *e_tail) = (ylag, elag);
    }

    /// Stops learning: from now on the measurements passed to [`HybridFbf::observe`] are
    /// the model's own predictions ([`HybridFbf::predict_pending`]), as after training
    /// from a recording.
    pub fn freeze(&mut self) {
        self.frozen = true;
        self.pre = None;
    }

    /// Whether the gate lets the data-driven model shape the next batch.
    pub fn trusted(&self) -> bool {
        self.trusted
    }

    /// The hybrid model's prediction ŷ_h of the batch just applied (ŷ_pb where there is
    /// no model yet): the stand-in for a measurement when there is no printer in the loop.
    pub fn predict_pending(&self) -> Vec<f64> {
        match &self.weights {
            Some(w) => {
                let mut out = Vec::with_capacity(self.pending_ypb.len());
                w.window_response(
                    &self.pending_ypb,
                    &self.ypb_tail,
                    &self.e_tail,
                    &self.pending_rf,
                    true,
                    &mut out,
                );
                out
            }
            None => self.pending_ypb.clone(),
        }
    }

    /// Starts a new receding horizon (a new motion chunk, the axis at rest) and keeps
    /// what was learnt: the data-driven model, its training sums, the trust gate, and the
    /// measured errors (the plant did not stop existing between chunks).
    pub fn restart(&mut self) {
        assert!(
            self.pending_ypb.is_empty(),
            "observe() the previous batch first"
        );
        self.h = Horizon::new(self.h.basis.clone());
        self.ref_before = None;
        self.rf_filters = None;
        self.rf_cache = FeatureCache::default();
        // ŷ_pb restarts at rest with the new horizon's model; lags from the old one would
        // read as a step that never happened.
        self.ypb_tail.clear();
    }

    /// Removes and returns the statistics gathered so far (a long print would otherwise
    /// keep one entry per batch).
    pub fn take_stats(&mut self) -> Vec<BatchStats> {
        std::mem::take(&mut self.stats)
    }

    /// Statistics of every batch so far.
    pub fn stats(&self) -> &[BatchStats] {
        &self.stats
    }

    /// The current weights, once trained.
    pub fn weights(&self) -> Option<&Weights> {
        self.weights.as_ref()
    }

    fn use_hybrid(&self) -> bool {
        self.weights.is_some()
            && self.h.j > 0
            && match self.cfg.gate {
                Gate::Warmup(n) => self.batches_trained >= n,
                Gate::Trust { .. } => self.trusted,
            }
    }

    /// The next batch of N_p command samples for the reference over the current window
    /// (N_w samples). Call [`HybridFbf::observe`] with the measured positions of this
    /// batch before the next call.
    pub fn next_batch(&mut self, window_ref: &[f64], out: &mut Vec<f64>) {
        self.next_batch_holding(window_ref, &[], out);
    }

    /// [`HybridFbf::next_batch`] with the command held still over `holds` (window samples,
    /// [`Hold`]): the hold rows join the window's least squares, hybrid or standard.
    pub fn next_batch_holding(&mut self, window_ref: &[f64], holds: &[Hold], out: &mut Vec<f64>) {
        let np = self.h.basis.config().batch;
        assert_eq!(
            window_ref.len(),
            self.h.basis.config().window,
            "window reference length"
        );
        assert!(
            self.pending_ypb.is_empty(),
            "observe() the previous batch first"
        );
        let rf = self.window_features(window_ref);
        let mut hybrid = self.use_hybrid();
        let mut sc = std::mem::take(&mut self.solve_scratch);
        // Ψ̃_PC γ_P, for the hybrid solve and the standard one it is checked against.
        let mut past = std::mem::take(&mut sc.past);
        if hybrid || (!holds.is_empty() && self.h.j > 0) {
            self.h.past_effect_into(&mut past);
        }
        let gamma_h = if hybrid {
            self.solve_hybrid(window_ref, &rf, &past, self.cfg.guarded, holds, &mut sc)
        } else {
            None
        };
        let guarded = self.cfg.guarded;
        let standard = |h: &Horizon| {
            if holds.is_empty() {
                h.solve_standard_given(window_ref, &past)
            } else {
                h.solve_standard_holding(window_ref, &past, holds)
            }
        };
        let gamma_c = if let (Some(gamma_h), false) = (&gamma_h, guarded) {
            gamma_h.clone()
        } else if let Some(gamma_h) = gamma_h {
            // A sanity bound: the hybrid command may depart from the standard one only by
            // about the size of the errors the printer has shown. A learnt model that has
            // drifted (it happened hours into a slow print, far from the training data) is
            // caught here, before its command is applied: the batch is standard FBF and
            // the gate must re-earn trust.
            let (departure, gamma_s) = if holds.is_empty() {
                let d = self
                    .h
                    .departure_from_standard(&gamma_h, window_ref, &past, &mut sc.r);
                (d, None)
            } else {
                let g = standard(&self.h);
                (self.h.batch_departure(&gamma_h, &g), Some(g))
            };
            if departure > SANITY_FACTOR * self.recent_error_mm + SANITY_MARGIN_MM {
                self.fallbacks += 1;
                self.trusted = false;
                self.gate_history.clear();
                hybrid = false;
                gamma_s.unwrap_or_else(|| standard(&self.h))
            } else {
                gamma_h
            }
        } else {
            if hybrid {
                // The learnt model failed the gain check.
                self.fallbacks += 1;
                self.trusted = false;
                self.gate_history.clear();
                hybrid = false;
            }
            if holds.is_empty() {
                self.h.solve_standard(window_ref)
            } else {
                standard(&self.h)
            }
        };
        sc.past = past;
        self.solve_scratch = sc;
        self.h.store(&gamma_c);
        // ŷ_pb of the applied batch: the model's output for the applied command.
        let first = self.h.j == 0;
        let before = self.h.model;
        self.h_before = Some((before, first));
        self.h.apply_batch(out);
        let mut f = if first {
            self.h.basis.model_at_rest(out[0])
        } else {
            before
        };
        self.pending_ypb = out.iter().map(|&u| f.push(u)).collect();
        if self.ypb_tail.is_empty() {
            // At rest before the start: ŷ_pb equals the first value.
            self.ypb_tail = vec![self.pending_ypb[0]; self.cfg.q - 1];
        }
        self.pending_rf = rf
            .get(..np * REFERENCE_FEATURES)
            .map(<[f64]>::to_vec)
            .unwrap_or_default();
        self.ref_before = Some(window_ref[np - 1]);
        self.stats.push(BatchStats {
            hybrid,
            physics_error_rms_mm: f64::NAN,
            hybrid_error_rms_mm: f64::NAN,
        });
    }

    /// Reference features of the window (filtered through G_pb from the filters' state
    /// after the last applied sample, when asked for); advances the filters by one batch.
    fn window_features(&mut self, window_ref: &[f64]) -> Vec<f64> {
        if self.cfg.features == Features::Paper {
            return Vec::new();
        }
        let before = self.ref_before.unwrap_or(window_ref[0]);
        let ts_s = self.h.basis.axis().ts_s();
        if self.cfg.features != Features::FilteredReference {
            return reference_features(window_ref, before, ts_s);
        }
        let n = window_ref.len();
        let np = self.h.basis.config().batch;
        let nr = REFERENCE_FEATURES;
        let c = &mut self.rf_cache;
        let same = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
        // The window slid by one batch since the last one, from the same filter states.
        let reuse = self.rf_filters.is_some()
            && n > 2 * np
            && c.window_ref.len() == n
            && c.second_last.is_some()
            && self.ref_before.map(f64::to_bits) == Some(c.window_ref[np - 1].to_bits())
            && same(&c.window_ref[np..], &window_ref[..n - np]);
        let keep = if reuse { n - np - 1 } else { 0 };
        let mut rf = Vec::with_capacity(n * nr);
        let mut ends = Vec::with_capacity(n / np);
        if reuse {
            rf.extend_from_slice(&c.rf[np * nr..(np + keep) * nr]);
            // Batch end m here is batch end m + 1 there, for the ends before `keep`.
            ends.extend_from_slice(&c.at_batch_ends[1..=keep / np]);
        }
        push_reference_features(window_ref, before, ts_s, keep, &mut rf);
        let mut f = if reuse {
            c.second_last.expect("checked")
        } else {
            let axis = *self.h.basis.axis();
            *self
                .rf_filters
                .get_or_insert_with(|| std::array::from_fn(|i| axis.filter_at_rest(rf[i])))
        };
        let mut second_last = None;
        for k in keep..n {
            for (i, fi) in f.iter_mut().enumerate() {
                let x = &mut rf[k * nr + i];
                *x = fi.push(*x);
            }
            if (k + 1) % np == 0 {
                ends.push(f);
            }
            if k + 2 == n {
                second_last = Some(f);
            }
        }
        // The filters advance by the batch about to be applied.
        self.rf_filters = Some(ends[0]);
        let c = &mut self.rf_cache;
        c.window_ref.clear();
        c.window_ref.extend_from_slice(window_ref);
        c.rf.clear();
        c.rf.extend_from_slice(&rf);
        c.at_batch_ends = ends;
        c.second_last = second_last;
        rf
    }

    /// The last batch was applied as `applied` instead of as computed (the travel range
    /// gave up part of the compensation): the physics model and ŷ_pb of the batch follow
    /// what was really applied. Call before [`HybridFbf::observe`].
    pub fn override_batch(&mut self, applied: &[f64]) {
        self.h.reapply(applied);
        let mut f = match self.h_before {
            Some((before, false)) => before,
            _ => self.h.basis.model_at_rest(applied[0]),
        };
        self.pending_ypb = applied.iter().map(|&u| f.push(u)).collect();
    }

    /// Takes the measured positions of the last batch (Eq. 28) and updates the
    /// data-driven model (Eq. 27).
    pub fn observe(&mut self, measured: &[f64]) {
        let ypb = std::mem::take(&mut self.pending_ypb);
        let rf = std::mem::take(&mut self.pending_rf);
        assert_eq!(
            measured.len(),
            ypb.len(),
            "one measurement per command sample"
        );
        let e: Vec<f64> = measured.iter().zip(&ypb).map(|(y, yp)| y - yp).collect();
        self.note_error(&e);
        // How did the model in force predict this batch, as the controller used it (errors
        // predicted through the batch, not measured)?
        let sq_phys: f64 = e.iter().map(|x| x * x).sum();
        // (Only the trust gate needs it: a fixed warm-up skips this pass.)
        let gated = matches!(self.cfg.gate, Gate::Trust { .. });
        let sc = &mut self.solve_scratch;
        let sq_hyb = self.weights.as_ref().filter(|_| gated).map(|w| {
            let input = WindowInput {
                v: &ypb,
                ypb_hist: &self.ypb_tail,
                e_hist: &self.e_tail,
                ref_features: &rf,
                affine: true,
            };
            w.window_response_with(&input, &mut sc.pred, &mut sc.resp);
            measured
                .iter()
                .zip(&sc.pred)
                .map(|(y, yh)| (y - yh).powi(2))
                .sum::<f64>()
        });
        let n = e.len() as f64;
        if let Some(s) = self.stats.last_mut() {
            s.physics_error_rms_mm = (sq_phys / n).sqrt();
            s.hybrid_error_rms_mm = sq_hyb.map_or(f64::NAN, |x| (x / n).sqrt());
        }
        // A frozen model's "measurements" are its own predictions: the gate stays as it was.
        let learning = !self.frozen;
        if let (Gate::Trust { ratio, samples }, Some(sq_hyb)) =
            (self.cfg.gate, sq_hyb.filter(|_| learning))
        {
            self.update_gate(sq_hyb, sq_phys, e.len(), ratio, samples);
        }
        let (mut yt, mut et) = (
            std::mem::take(&mut self.ypb_tail),
            std::mem::take(&mut self.e_tail),
        );
        self.train(&mut yt, &mut et, &ypb, &e, &rf, learning);
        (self.ypb_tail, self.e_tail) = (yt, et);
    }

    /// Eq. 26: the current coefficients minimising ‖y_d − ŷ_h‖ over the window.
    ///
    /// `None` when the learnt model's response to the command differs from the physics
    /// model's by more than [`GAIN_TOLERANCE`] or [`MODE_SHIFT_TOLERANCE`] (relative, over
    /// the window): a data-driven
    /// model that claims the command has lost (or multiplied) its effect — or whose error
    /// recursion has become unstable — would turn the solve into an explosion. The caller
    /// then uses standard FBF for the batch.
    fn solve_hybrid(
        &self,
        window_ref: &[f64],
        rf: &[f64],
        past: &[f64],
        guarded: bool,
        holds: &[Hold],
        sc: &mut SolveScratch,
    ) -> Option<DVector<f64>> {
        let w = self.weights.as_ref().expect("trained");
        // Two responses, in one pass: `free`, the unalterable part and the past's effect
        // (ŷ_h with γ_C = 0, Eq. 24 without the γ_C term: the recursion on
        // ŷ_P = Ψ̃_PC γ_P = `past` with the measured histories), and `h`, for L_dd,a Ψ̃_C:
        // column c is the response to the first current column delayed by c·κ (both
        // operators are causal and time-invariant).
        // `h`, the normal matrix made from it and its factor depend on the weights only:
        // they are kept until the weights are solved again.
        let psi = self.h.basis.psi_tilde();
        let col0 = psi.column(0);
        let (kappa, m) = (self.h.basis.config().knot_spacing, psi.ncols());
        let free_input = WindowInput {
            v: past,
            ypb_hist: &self.ypb_tail,
            e_hist: &self.e_tail,
            ref_features: rf,
            affine: true,
        };
        let mut free = std::mem::take(&mut sc.free);
        let mut basis = std::mem::take(&mut sc.basis);
        if basis.version == Some(self.weights_version) {
            // One lane of the pair: the same arithmetic (Weights::window_response_pair).
            w.window_response_with(&free_input, &mut free, &mut sc.resp);
        } else {
            let mut zeros = std::mem::take(&mut sc.zeros);
            zeros.clear();
            zeros.resize(self.cfg.p.max(self.cfg.q), 0.0);
            w.window_response_pair_with(
                &free_input,
                &WindowInput {
                    v: col0.as_slice(),
                    ypb_hist: &zeros[..self.cfg.q - 1],
                    e_hist: &zeros[..self.cfg.p],
                    ref_features: &[],
                    affine: false,
                },
                &mut free,
                &mut basis.h,
                &mut sc.resp,
            );
            sc.zeros = zeros;
            let (mut diff, mut norm, mut sum_h, mut sum_0) = (0.0, 0.0, 0.0, 0.0);
            for (a, b) in basis.h.iter().zip(&col0) {
                diff += (a - b) * (a - b);
                norm += b * b;
                sum_h += a;
                sum_0 += b;
            }
            // (Both false for NaN too.)
            let static_diff = (sum_h - sum_0).abs();
            let shape_tolerance = if static_diff <= STATIC_GAIN_AGREES * sum_0.abs() {
                MODE_SHIFT_TOLERANCE
            } else {
                GAIN_TOLERANCE
            };
            basis.within = diff <= shape_tolerance * shape_tolerance * norm
                && static_diff <= STATIC_GAIN_TOLERANCE * sum_0.abs();
            shifted_normal_matrix(&basis.h, kappa, m, &mut basis.factor);
            basis.inv.clear();
            basis.inv.resize(m, 0.0);
            basis.factored = factor_spd_in_place(&mut basis.factor, &mut basis.inv);
            basis.version = Some(self.weights_version);
            basis.uses = 0;
            basis.applied.clear();
        }
        let r = &mut sc.r;
        r.clear();
        r.extend(window_ref.iter().zip(&free).map(|(y, f)| y - f));
        let n_a = self.h.basis.config().batch / kappa;
        let gamma = (basis.within || !guarded).then(|| {
            basis.uses += 1;
            if !holds.is_empty() {
                // Holds in the window: the shifted basis as a dense matrix, its rows and
                // the hold rows in one least squares (a few windows per hold).
                let mm = shifted_matrix(&basis.h, kappa, m);
                let (rows, rhs) = self.h.hold_rows(holds);
                return solve_stacked(&mm, r, &rows, &rhs);
            }
            if !basis.factored {
                return shifted_by_qr(&basis.h, kappa, m, r);
            }
            if basis.uses >= 2 && n_a < m {
                // Weights kept from an earlier batch: only the coefficients this batch
                // applies are needed (the next window solves the others anew), n_a dot
                // products instead of Mᵀr and two triangular solves.
                if basis.applied.is_empty() {
                    basis.build_applied(kappa, m, n_a);
                }
                let n = r.len();
                return DVector::from_iterator(
                    n_a,
                    basis
                        .applied
                        .chunks_exact(n)
                        .map(|row| crate::num::spd::dot(row, r)),
                );
            }
            let mut x = shifted_rhs(&basis.h, kappa, m, r);
            solve_factored(&basis.factor, &basis.inv, &mut x);
            DVector::from_vec(x)
        });
        (sc.free, sc.basis) = (free, basis);
        gamma
    }

    /// Shapes a whole reference against a plant: `plant` receives each batch command and
    /// returns the measured positions. Returns the command, same length as the reference.
    pub fn run(
        &mut self,
        reference: &[f64],
        mut plant: impl FnMut(&[f64]) -> Vec<f64>,
    ) -> Vec<f64> {
        let cfg = self.h.basis.config();
        let this = std::cell::RefCell::new(self);
        run_receding(
            reference,
            cfg,
            |w, out| this.borrow_mut().next_batch(w, out),
            |u| {
                let y = plant(u);
                this.borrow_mut().observe(&y);
            },
        )
    }
}

/// Buffers of one batch's training, kept between batches.
#[derive(Debug, Clone, Default)]
struct TrainScratch {
    yy: Vec<f64>,
    ye: Vec<f64>,
    ee: Vec<f64>,
    y1: Vec<f64>,
    e1: Vec<f64>,
    ones: Vec<f64>,
    /// The reference features' rows of the batch sums.
    acc: Vec<f64>,
    /// The batch's Σφφᵀ (lower triangle, column-major dim × dim) and Σφ·e_pb.
    g: Vec<f64>,
    b: Vec<f64>,
    /// The ridge solve's factor and weights.
    factor: Vec<f64>,
    w: Vec<f64>,
}

/// Σφφᵀ (its lower triangle, column-major; the entries above the diagonal are not set) and
/// Σφ·e_pb over one batch of `n` samples for φ(k) = [1, Y[k..k+q], E[k..k+p],
/// R[k]] and target E[k+p], into `s.g` and `s.b` (the other buffers of `s` are scratch),
/// where `ylag` holds ŷ_pb from q − 1 samples before the batch, `elag` e_pb from p samples
/// before it, and `rf` the n × n_r reference features. The lag blocks are
/// [`lagged_products_into`]; only the reference features are summed directly.
#[allow(clippy::too_many_arguments)]
fn batch_sums_into(
    ylag: &[f64],
    elag: &[f64],
    rf: &[f64],
    q: usize,
    p: usize,
    n_r: usize,
    n: usize,
    s: &mut TrainScratch,
) {
    let dim = 1 + q + p + n_r;
    let (oy, oe, or) = (1, 1 + q, 1 + q + p);
    // Every buffer below is written whole before it is read (lagged_products_into sets
    // every entry; g only below the diagonal, the part the ridge reads): resized, never
    // cleared, they are not zeroed again each batch.
    let lagged = |buf: &mut Vec<f64>, a: &[f64], b: &[f64], na: usize, nb: usize| {
        buf.resize(na * nb, 0.0);
        lagged_products_into(a, b, na, nb, n, buf);
    };
    s.ones.resize(n + p + q, 1.0);
    lagged(&mut s.yy, ylag, ylag, q, q);
    lagged(&mut s.ye, ylag, elag, q, p + 1);
    lagged(&mut s.ee, elag, elag, p, p + 1);
    lagged(&mut s.y1, ylag, &s.ones, q, 1);
    lagged(&mut s.e1, elag, &s.ones, p + 1, 1);
    let (yy, ye, ee, y1, e1) = (&s.yy, &s.ye, &s.ee, &s.y1, &s.e1);
    let (ny, ne) = (q, p + 1); // row lengths of the row-major blocks
    s.g.resize(dim * dim, 0.0);
    s.b.resize(dim, 0.0);
    let (g, b) = (&mut s.g, &mut s.b);
    // Entry (row i, column j ≤ i) of the column-major lower triangle.
    let at = |i: usize, j: usize| j * dim + i;
    g[at(0, 0)] = n as f64;
    b[0] = e1[p];
    for i in 0..q {
        g[at(oy + i, 0)] = y1[i];
        b[oy + i] = ye[i * ne + p];
        for j in 0..=i {
            g[at(oy + i, oy + j)] = yy[i * ny + j];
        }
    }
    for l in 0..p {
        g[at(oe + l, 0)] = e1[l];
        b[oe + l] = ee[l * ne + p];
        for i in 0..q {
            g[at(oe + l, oy + i)] = ye[i * ne + l];
        }
        for m in 0..=l {
            g[at(oe + l, oe + m)] = ee[l * ne + m];
        }
    }
    // Reference features: direct sums against every other feature and the target, row c
    // (of the lower triangle) into acc[c·dim..] and acc[n_r·dim + c], contiguous.
    // φ(k) is [1, ylag[k..k+q], elag[k..k+p], rf[k]]: each part is read where it lies.
    let acc = &mut s.acc;
    acc.clear();
    acc.resize(n_r * dim + n_r, 0.0);
    let axpy = |row: &mut [f64], x: f64, f: &[f64]| {
        for (r, f) in row.iter_mut().zip(f) {
            *r += x * f;
        }
    };
    for k in 0..n {
        if n_r == 0 {
            break;
        }
        let rk = &rf[k * n_r..(k + 1) * n_r];
        let target = elag[k + p];
        let (rows, rhs) = acc.split_at_mut(n_r * dim);
        for (c, row) in rows.chunks_exact_mut(dim).enumerate() {
            let x = rk[c];
            row[0] += x * 1.0;
            axpy(&mut row[oy..oe], x, &ylag[k..k + q]);
            axpy(&mut row[oe..or], x, &elag[k..k + p]);
            axpy(&mut row[or..=or + c], x, &rk[..=c]);
            rhs[c] += x * target;
        }
    }
    for c in 0..n_r {
        for a in 0..=or + c {
            g[at(or + c, a)] = acc[c * dim + a];
        }
        b[or + c] = acc[n_r * dim + c];
    }
}

/// Least squares min ‖r − M γ‖ where column c of M (n × m) is `h` delayed by c·κ.
///
/// The normal matrix entries are lagged correlations of `h` truncated at the window end,
/// (MᵀM)[a][b] = Σ_{t=0}^{n−1−bκ} h(t)·h(t+(b−a)κ) for b ≥ a, so MᵀM costs O(m·n) instead
/// of O(m²·n); then Cholesky (no inverse). Falls back to QR of M when MᵀM is not
/// numerically positive definite. The controller composes the same three pieces, keeping
/// the factor of MᵀM between weight solves.
pub fn solve_shifted(h: &[f64], kappa: usize, m: usize, r: &[f64]) -> DVector<f64> {
    let mut a = Vec::new();
    shifted_normal_matrix(h, kappa, m, &mut a);
    let mut x = shifted_rhs(h, kappa, m, r);
    if solve_spd_in_place(&mut a, &mut x) {
        DVector::from_vec(x)
    } else {
        shifted_by_qr(h, kappa, m, r)
    }
}

/// MᵀM of [`solve_shifted`] into `a`, row-major m × m (both triangles).
fn shifted_normal_matrix(h: &[f64], kappa: usize, m: usize, a: &mut Vec<f64>) {
    use crate::num::spd::dot;
    let n = h.len();
    a.clear();
    a.resize(m * m, 0.0);
    for d in 0..m {
        let lag = d * kappa;
        if lag >= n {
            break;
        }
        // Entry (c, c + d) sums t < n − (c + d)κ: from the largest c (the shortest sum)
        // down, each adds one κ-sample block — short independent dot products, where a
        // running prefix sum would be one long chain of dependent additions.
        let len = n - lag;
        let count = (m - d).min(len.div_ceil(kappa));
        let (mut acc, mut t0) = (0.0, 0);
        for c in (0..count).rev() {
            let end = len - c * kappa;
            acc += dot(&h[t0..end], &h[t0 + lag..end + lag]);
            t0 = end;
            a[(c + d) * m + c] = acc;
            a[c * m + c + d] = acc;
        }
    }
}

/// Mᵀr of [`solve_shifted`].
fn shifted_rhs(h: &[f64], kappa: usize, m: usize, r: &[f64]) -> Vec<f64> {
    use crate::num::spd::dot;
    let n = h.len();
    (0..m)
        .map(|c| {
            let lag = c * kappa;
            if lag >= n {
                0.0
            } else {
                dot(&h[..n - lag], &r[lag..])
            }
        })
        .collect()
}

/// [`solve_shifted`] by QR of M, for when MᵀM is not numerically positive definite.
fn shifted_by_qr(h: &[f64], kappa: usize, m: usize, r: &[f64]) -> DVector<f64> {
    LeastSquares::new(&shifted_matrix(h, kappa, m)).solve(&DVector::from_column_slice(r))
}

/// M = L_dd,a Ψ̃_C as a dense matrix: column c is `h` delayed by c·κ.
fn shifted_matrix(h: &[f64], kappa: usize, m: usize) -> DMatrix<f64> {
    let n = h.len();
    DMatrix::from_fn(n, m, |k, c| {
        if k >= c * kappa {
            h[k - c * kappa]
        } else {
            0.0
        }
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn weights(q: usize, p: usize) -> Weights {
        Weights {
            bias: 0.003,
            ypb: (0..q).map(|i| 0.01 * (i as f64 + 1.0) - 0.02).collect(),
            epb: (0..p).map(|l| 0.3 / (1.0 + (p - l) as f64)).collect(),
            reference: Vec::new(),
        }
    }

    #[test]
    fn recursion_equals_the_appendix_matrix() {
        let (q, p, nw) = (4, 12, 30);
        let w = weights(q, p);
        let l = appendix_l_dd(&w, nw);
        assert_eq!((l.nrows(), l.ncols()), (nw, nw + q + p));
        let v: Vec<f64> = (0..nw).map(|k| (k as f64 * 0.3).sin() * 10.0).collect();
        let yh: Vec<f64> = (0..q - 1).map(|i| 5.0 + i as f64).collect();
        let eh: Vec<f64> = (0..p).map(|l| 0.01 * (l as f64).cos()).collect();
        let mut x = vec![1.0];
        x.extend(&yh);
        x.extend(&v);
        x.extend(&eh);
        let via_matrix = &l * DVector::from_vec(x);
        let mut via_recursion = Vec::new();
        w.window_response(&v, &yh, &eh, &[], true, &mut via_recursion);
        for k in 0..nw {
            assert!(
                (via_matrix[k] - via_recursion[k]).abs() < 1e-9 * (1.0 + via_matrix[k].abs()),
                "row {k}"
            );
        }
    }

    #[test]
    fn alterable_part_is_lower_triangular_toeplitz() {
        let (q, p, nw) = (4, 10, 25);
        let l = appendix_l_dd(&weights(q, p), nw);
        let a = l.columns(q, nw);
        for i in 0..nw {
            for j in 0..nw {
                if j > i {
                    assert_eq!(a[(i, j)], 0.0);
                } else if i > 0 && j > 0 {
                    assert!((a[(i, j)] - a[(i - 1, j - 1)]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn batch_sums_equal_per_sample_accumulation() {
        let (q, p, n_r, n) = (4, 7, 2, 25);
        let ylag: Vec<f64> = (0..q - 1 + n)
            .map(|k| 10.0 + (k as f64 * 0.2).sin())
            .collect();
        let elag: Vec<f64> = (0..p + n).map(|k| 0.01 * (k as f64 * 0.5).cos()).collect();
        let rf: Vec<f64> = (0..n * n_r).map(|k| (k as f64 * 0.11).sin()).collect();
        let mut sums = TrainScratch::default();
        batch_sums_into(&ylag, &elag, &rf, q, p, n_r, n, &mut sums);
        let dim = 1 + q + p + n_r;
        // The lower triangle, mirrored.
        let g = DMatrix::from_fn(dim, dim, |i, j| sums.g[i.min(j) * dim + i.max(j)]);
        let b = DVector::from_vec(sums.b);
        let mut gd = DMatrix::zeros(dim, dim);
        let mut bd = DVector::zeros(dim);
        for k in 0..n {
            let mut phi = vec![1.0];
            phi.extend(&ylag[k..k + q]);
            phi.extend(&elag[k..k + p]);
            phi.extend(&rf[k * n_r..(k + 1) * n_r]);
            for i in 0..dim {
                for j in 0..dim {
                    gd[(i, j)] += phi[i] * phi[j];
                }
                bd[i] += phi[i] * elag[k + p];
            }
        }
        assert!(
            (&g - &gd).norm() < 1e-10 * gd.norm(),
            "{}",
            (&g - &gd).norm()
        );
        assert!((&b - &bd).norm() < 1e-12 * (1.0 + bd.norm()));
    }

    /// RMS prediction error (mm) of the improved controller (memory `memory_s`) over the
    /// last 5 s of shaping 80 s of a periodic reference on the paper's x axis, whose cable
    /// stiffness is `early_cable` for the first 40 s and the paper's 1.0 after.
    fn weights_after_a_change(memory_s: f64, early_cable: f64) -> f64 {
        use crate::model::{SimOptions, VirtualAxis};
        use crate::profile::{Effect, Profile};
        let p = Profile::paper_profile();
        let ts = p.sample_time_s;
        let mut early = p.axes.x.clone();
        for e in &mut early.effects {
            if let Effect::CableStiffness { coefficient } = e {
                *coefficient = early_cable;
            }
        }
        let n = 80_000;
        let r: Vec<f64> = (0..n)
            .map(|k| {
                let t = k as f64 * ts;
                let ramp = (t / 0.5).min(1.0);
                30.0 + ramp * 10.0 * ((2.0 * PI * 0.7 * t).sin() + 0.5 * (2.0 * PI * 1.9 * t).sin())
            })
            .collect();
        let basis = Arc::new(FbfBasis::new(
            &p.axes.x.model,
            ts,
            HybridConfig::improved_fbf(),
        ));
        let mut c = HybridFbf::new(
            basis,
            HybridConfig {
                memory_s,
                ..HybridConfig::improved()
            },
        );
        let mut plants = [
            VirtualAxis::new(&early, ts, SimOptions::default()).unwrap(),
            VirtualAxis::new(&p.axes.x, ts, SimOptions::default()).unwrap(),
        ];
        let (mut k, mut started) = (0usize, [false; 2]);
        c.run(&r, |u| {
            u.iter()
                .map(|&u| {
                    let i = usize::from(k >= n / 2);
                    k += 1;
                    if started[i] {
                        plants[i].step(u)
                    } else {
                        started[i] = true;
                        plants[i].start(u).unwrap()
                    }
                })
                .collect()
        });
        // RMS of the hybrid model's prediction error over the last 5 s.
        let last: Vec<f64> = c
            .stats()
            .iter()
            .rev()
            .take(250)
            .map(|s| s.hybrid_error_rms_mm)
            .collect();
        (last.iter().map(|x| x * x).sum::<f64>() / last.len() as f64).sqrt()
    }

    /// Back and forth along one axis at constant acceleration (Klipper's motion law):
    /// `n` moves of 20 to 60 mm at 200 mm/s and 20 000 mm/s², with short rests.
    pub(crate) fn trapezoid_moves(n: usize) -> Vec<f64> {
        let (a, v_max, ts) = (20_000.0, 200.0, 1e-3);
        let mut r = vec![0.0; 100];
        let mut x = 0.0f64;
        for i in 0..n {
            let len = 20.0 + 40.0 * ((i as f64 * 0.77).sin() * 0.5 + 0.5);
            let dir = if i % 2 == 0 { 1.0 } else { -1.0 };
            let (mut s, mut v) = (0.0f64, 0.0f64);
            while s < len {
                let brake = v * v / (2.0 * a) >= len - s;
                v = if brake {
                    (v - a * ts).max(0.0)
                } else {
                    (v + a * ts).min(v_max)
                };
                if v == 0.0 {
                    break;
                }
                s = (s + v * ts).min(len);
                r.push(x + dir * s);
            }
            x += dir * s;
            r.extend(std::iter::repeat_n(x, 30));
        }
        r.extend(std::iter::repeat_n(x, 300));
        r
    }

    #[test]
    fn the_data_driven_model_learns_a_mode_the_physics_model_has_5_percent_off() {
        // The K1 Max's axes (x 0.6 kg at 58 Hz, y 1.1 kg at 42 Hz) as the controllers know
        // them, with the main job's B-splines for that profile; the printer rings 5 % lower
        // or higher. The learnt model corrects it: the hybrid controller tracks far better
        // than standard FBF on the same B-splines. (On y at 5 % low the learnt response
        // differs from G_pb's by 0.6–0.75 over the window: the gain check refused it at 0.7
        // before MODE_SHIFT_TOLERANCE: 122 of 743 batches standard, 7.9 µm.)
        let k1 = crate::profile::Profile::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/machine-profiles/creality-k1-max.json"
        )))
        .unwrap();
        let [cfg, _] = crate::control::settings::printer_configs(
            &k1,
            crate::control::settings::HYBRID_BATCH_S,
        );
        let r = trapezoid_moves(60);
        for axis in [&k1.axes.x, &k1.axes.y] {
            let model = axis.model;
            for scale in [0.95, 1.05] {
                let plant = crate::profile::MotionAxis {
                    model: crate::profile::AxisModel {
                        damping_kg_s: model.damping_kg_s * scale,
                        stiffness_kg_s2: model.stiffness_kg_s2 * scale * scale,
                        ..model
                    },
                    limits: axis.limits,
                    effects: Vec::new(),
                };
                let run = |c| {
                    crate::control::track::run_axis(
                        &r,
                        &model,
                        &plant,
                        k1.sample_time_s,
                        c,
                        crate::model::SimOptions::default(),
                    )
                    .unwrap()
                };
                let fbs = run(crate::control::track::Controller::Fbs(FbfConfig {
                    batch: 100,
                    ..cfg
                }))
                .error_um(&r)
                .0;
                let hybrid = run(crate::control::track::Controller::Hybrid(
                    cfg,
                    HybridConfig::improved(),
                ));
                let standard = hybrid.batches.iter().filter(|b| !b.hybrid).count();
                let hybrid = hybrid.error_um(&r).0;
                // The first batches are standard by design (the trust gate's warm-up).
                assert!(
                    hybrid < 0.5 * fbs && standard <= 50,
                    "{:.0} Hz ×{scale}: hybrid {hybrid:.2} µm ({standard} standard batches), fbs {fbs:.2} µm",
                    model.natural_frequency_hz()
                );
            }
        }
    }

    #[test]
    fn a_finite_memory_forgets_what_the_print_did_long_ago() {
        // Two runs that differ only in their first 40 s (the cable three times as stiff):
        // with a 2 s memory, 40 s later they predict the printer equally well; with the
        // paper's infinite memory the first 40 s still weigh as much as the last.
        let same = weights_after_a_change(2.0, 1.0);
        let other = weights_after_a_change(2.0, 3.0);
        let same_inf = weights_after_a_change(f64::INFINITY, 1.0);
        let other_inf = weights_after_a_change(f64::INFINITY, 3.0);
        assert!(
            (other - same).abs() < 0.01 * same,
            "finite memory: {other} mm vs {same} mm"
        );
        assert!(
            other_inf > 3.0 * same_inf,
            "infinite memory: {other_inf} vs {same_inf}"
        );
        assert!(same < same_inf, "{same} vs {same_inf}");
    }

    #[test]
    fn reused_window_features_equal_filtering_the_whole_window_bit_for_bit() {
        // Each window's filtered reference features, taken partly from the last window,
        // are what filtering the whole window from the same filter states gives.
        let p = crate::profile::Profile::paper_profile();
        let ts = p.sample_time_s;
        let cfg = HybridConfig::improved_fbf();
        let basis = Arc::new(FbfBasis::new(&p.axes.x.model, ts, cfg));
        let mut c = HybridFbf::new(basis, HybridConfig::improved());
        let r: Vec<f64> = (0..3000)
            .map(|k| 20.0 * (k as f64 * ts * 2.0 * PI * 0.9).sin().powi(3))
            .collect();
        let mut reused = 0;
        let mut k = 0;
        while k + cfg.window <= r.len() {
            let w = &r[k..k + cfg.window];
            let mut fresh = c.clone();
            fresh.rf_cache = FeatureCache::default();
            let whole = fresh.window_features(w);
            reused += usize::from(c.rf_cache.second_last.is_some());
            let mut cached = c.clone();
            let got = cached.window_features(w);
            assert_eq!(
                got.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                whole.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                "window at {k}"
            );
            // Apply the batch as the loop does (a plant that is the model itself).
            let mut out = Vec::new();
            c.next_batch(w, &mut out);
            let y = c.predict_pending();
            c.observe(&y);
            k += cfg.batch;
        }
        assert!(reused > 100, "{reused}");
    }

    #[test]
    fn paired_window_responses_equal_single_ones_bit_for_bit() {
        let (q, p, nw) = (4, 10, 200);
        let mut w = weights(q, p);
        w.reference = vec![0.2, -0.1];
        let v: Vec<f64> = (0..nw).map(|k| (k as f64 * 0.3).sin() * 10.0).collect();
        let col: Vec<f64> = (0..nw).map(|k| (-(k as f64) / 40.0).exp()).collect();
        let yh: Vec<f64> = (0..q - 1).map(|i| 5.0 + i as f64).collect();
        let eh: Vec<f64> = (0..p).map(|l| 0.01 * (l as f64).cos()).collect();
        let rf: Vec<f64> = (0..2 * nw).map(|i| (i as f64 * 0.01).sin()).collect();
        let (zy, ze) = (vec![0.0; q - 1], vec![0.0; p]);
        let a = WindowInput {
            v: &v,
            ypb_hist: &yh,
            e_hist: &eh,
            ref_features: &rf,
            affine: true,
        };
        let b = WindowInput {
            v: &col,
            ypb_hist: &zy,
            e_hist: &ze,
            ref_features: &[],
            affine: false,
        };
        let (mut pa, mut pb, mut sa, mut sb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        w.window_response_pair(&a, &b, &mut pa, &mut pb);
        w.window_response(&v, &yh, &eh, &rf, true, &mut sa);
        w.window_response(&col, &zy, &ze, &[], false, &mut sb);
        let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&pa), bits(&sa));
        assert_eq!(bits(&pb), bits(&sb));
    }

    #[test]
    fn weights_are_solved_every_batch_for_a_minute_then_at_the_refresh_rate_and_the_kept_solve_equals_a_fresh_one(
    ) {
        use crate::model::{SimOptions, VirtualAxis};
        use crate::profile::Profile;
        let p = Profile::paper_profile();
        let ts = p.sample_time_s;
        let n = 70_000; // 70 s: the last 10 s past FULL_RATE_DATA_S
        let r: Vec<f64> = (0..n)
            .map(|k| {
                let t = k as f64 * ts;
                30.0 + (t / 0.5).min(1.0) * 10.0 * (2.0 * PI * 0.7 * t).sin()
            })
            .collect();
        let cfg = HybridConfig::improved_fbf();
        let basis = Arc::new(FbfBasis::new(&p.axes.x.model, ts, cfg));
        let mut c = HybridFbf::new(basis, HybridConfig::improved());
        let mut plant = VirtualAxis::new(&p.axes.x, ts, SimOptions::default()).unwrap();
        let (mut out, mut y) = (Vec::new(), Vec::new());
        let (mut solves_late, mut batches_late, mut compared, mut by_rows) =
            (0u64, 0u64, 0usize, 0usize);
        let last = *r.last().unwrap();
        for j in 0..n / cfg.batch {
            let window: Vec<f64> = (0..cfg.window)
                .map(|k| r.get(j * cfg.batch + k).copied().unwrap_or(last))
                .collect();
            // A copy that must rebuild the basis solve (and then solves the whole window)
            // gives the same batch: bit for bit while the kept solve also solves the whole
            // window, to rounding once it applies its rows of the solution operator.
            let mut fresh = c.clone();
            fresh.solve_scratch.basis = BasisSolve::default();
            let mut fresh_out = Vec::new();
            fresh.next_batch(&window, &mut fresh_out);
            let before = c.weights_version;
            let reused = c.solve_scratch.basis.version == Some(before);
            c.next_batch(&window, &mut out);
            if c.solve_scratch.basis.applied.is_empty() {
                assert_eq!(
                    out.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    fresh_out.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    "batch {j}"
                );
            } else {
                for (a, b) in out.iter().zip(&fresh_out) {
                    assert!(
                        (a - b).abs() <= 1e-12 * (1.0 + b.abs()),
                        "batch {j}: {a} vs {b}"
                    );
                }
                by_rows += usize::from(c.use_hybrid());
            }
            compared += usize::from(reused && c.use_hybrid());
            y.clear();
            if j == 0 {
                y.push(plant.start(out[0]).unwrap());
                plant.run_batch_into(&out[1..], &mut y);
            } else {
                plant.run_batch_into(&out, &mut y);
            }
            let data_before = c.data_s;
            c.observe(&y);
            let solved = c.weights_version - before;
            if data_before + 1e-9 < FULL_RATE_DATA_S - 0.02 {
                assert_eq!(solved, 1, "batch {j}: every batch in the first minute");
            } else {
                solves_late += solved;
                batches_late += 1;
            }
        }
        assert!(batches_late > 400, "{batches_late}");
        let expected = batches_late / IMPROVED_REFRESH_BATCHES as u64;
        assert!(
            solves_late.abs_diff(expected) <= 1,
            "{solves_late} solves in {batches_late} batches"
        );
        assert!(compared > 300, "kept solves compared: {compared}");
        assert!(by_rows > 300, "solves by the applied rows: {by_rows}");
    }

    #[test]
    fn fixed_lag_error_recursions_equal_the_general_one_bit_for_bit() {
        for p in [10usize, 50, 7] {
            let we: Vec<f64> = (0..p)
                .map(|i| 0.9 / p as f64 * (1.0 + (i as f64).sin()))
                .collect();
            let hist: Vec<[f64; 2]> = (0..p)
                .map(|i| [(i as f64 * 0.3).cos(), 1e-3 * i as f64])
                .collect();
            let known0: Vec<[f64; 2]> = (0..200).map(|k| [(k as f64 * 0.05).sin(), 0.01]).collect();
            let (mut e1, mut k1) = (hist.clone(), known0.clone());
            error_recursion(&we, &mut e1, &mut k1);
            let (mut e2, mut k2) = (hist.clone(), known0.clone());
            error_recursion_any(&we, &mut e2, &mut k2);
            let bits = |v: &[[f64; 2]]| v.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&k1), bits(&k2), "p = {p}");
            assert_eq!(bits(&e1), bits(&e2), "p = {p}");
            assert!(k1.iter().all(|x| x[0].is_finite()) && k1[199][0] != known0[199][0]);
        }
    }

    #[test]
    fn shifted_least_squares_equals_dense_qr() {
        let n = 200;
        let kappa = 10;
        let m = 20;
        let h: Vec<f64> = (0..n)
            .map(|k| (1.0 - (-(k as f64) / 30.0).exp()) * (k as f64 * 0.1).cos())
            .collect();
        let r: Vec<f64> = (0..n).map(|k| (k as f64 * 0.037).sin()).collect();
        let fast = solve_shifted(&h, kappa, m, &r);
        let mm = DMatrix::from_fn(n, m, |k, c| {
            if k >= c * kappa {
                h[k - c * kappa]
            } else {
                0.0
            }
        });
        let dense = LeastSquares::new(&mm).solve(&DVector::from_vec(r));
        assert!(
            (&fast - &dense).norm() <= 1e-8 * (1.0 + dense.norm()),
            "{fast} vs {dense}"
        );
    }
}
