//! Drift tracking between lines: the slow part of the monitored error, fed forward.
//!
//! The prescan and fit absorb drift frame by frame, but a scanner just switched on
//! creeps and warms up within a frame too: at 1 line/s the offset of an 18 µm scan
//! moves by 0.2 % of the range over 16 lines. With the sensor read while imaging
//! (`monitor_sensor`), each line's error `reference − reading` is reduced to an offset
//! and a slope per half line by least squares over its whole half (tens of thousands
//! of samples: the sensor's noise falls below a nanometre), and the drive of the lines
//! that follow is corrected by `gain ×` that much, an integral action across lines.
//! Only those four numbers a line reach the drive, once a line; the drive within a
//! line stays the smooth fitted one, so the sensor's noise does not. The lines before
//! the image (the lead-in's) are averaged as they come (weight `1/(n + 2)` on the
//! `n`-th), so an offset left since the prescan is taken out before the image begins
//! (a lead-in that learns the drift's rate as well takes the offset and the rate by a
//! Kalman filter instead: [`DriftTracker::learning_rate_in_lead_in`]);
//! in the image ([`DriftTracker::begin_image`]) an alpha-beta tracker follows the
//! drift and its rate. The offset's rate, in the lead-in's filter and in the image,
//! is one for both halves, learned from their common offset (drift moves the whole
//! loop); each half's own offset takes out what differs between them. The tracker's
//! gain is the line period over
//! [`DRIFT_TIME_CONSTANT_S`] (at most [`MAX_FAST_LINE_DRIFT_GAIN`];
//! [`LIVE_DRIFT_TIME_CONSTANT_S`] on lines also corrected live, at most
//! [`MAX_DRIFT_GAIN`]), so that the image's lines move by no more than
//! the drift does.
//!
//! On a slow line that alone leaves the scanner's offset wander within the line: a
//! line-to-line step of the wander (σ·√(2T/τ) for an Ornstein–Uhlenbeck offset) blurs
//! the image as noise would. On lines of at least [`LIVE_MIN_LINE_S`], the common
//! offset of both halves is also corrected live, sample by sample: an integral action
//! of time constant [`live_time_constant_s`] (an eighth or a quarter of a second) on
//! the error read, added to the drive of the samples not yet written. It passes the sensor's
//! noise only below about a hertz, averaged over `τ·f_s` readings (0.6 or 0.45 nm of a
//! 100 nm sensor at 100 kHz), and, as a first-order loop, it only ever shrinks what it
//! sees.

use crate::control::{Half, ScanLine};
use crate::postfit::fit::{Fit, Polynomial};

/// Most of a line's measured offset and slope corrected on the next line, on lines
/// also corrected live (2 lines/s and slower).
pub const MAX_DRIFT_GAIN: f64 = 0.5;

/// The same on lines the live correction does not follow (faster than 2 lines/s): a
/// quarter. There the correction moves the drive by a step between lines, and a step
/// shakes the hysteresis (Bouc–Wen's minor loops do not close): at 4 lines/s half a
/// line's offset a line made the image's noise 1.1–1.5 nm, a quarter at most 1.0 nm
/// (BENCHMARKS.md, "Drift tracking at half a second").
pub const MAX_FAST_LINE_DRIFT_GAIN: f64 = 0.25;

/// The time constant of the integral action across lines, s: the gain per line is
/// the line period over it (at most [`MAX_FAST_LINE_DRIFT_GAIN`]). Half a second
/// follows warm-up and creep (a few nm/s once the scanner has been on for seconds) to
/// within nanometres, and averages each line's measurement noise (σ over √ samples a
/// half: 2.8 nm at 40 lines/s, 0.9 nm at 4 lines/s) and the scanner's own
/// line-to-line motion over several lines, so that it adds a fraction of a nanometre
/// of noise to the image. A first frame needs it shorter than the second it was: the
/// rate it learns in its lead-in is carried on slowing as creep after the move does,
/// while a fresh scanner's own creep (since it was powered) slows later, and over a
/// second the image's lines fell behind it by 6–9 nm at 10 lines/s (0.5 s: first
/// frames × 0.95–0.97 RMS over the grid, the noise × 1.06–1.09, BENCHMARKS.md).
pub const DRIFT_TIME_CONSTANT_S: f64 = 0.5;

/// The time constant of the integral action across lines on lines that are also
/// corrected live, s: there the live correction follows the common offset within the
/// line, and the correction between lines has only what it does not (the slope, the
/// halves' difference, and taking the live one's share over), which warm-up moves
/// over minutes. Four seconds average each line's measurement noise over eight lines
/// at 2 lines/s: with a second there the image's noise was 1.06–1.2 nm on a first
/// frame, with this 0.91–0.97 nm (BENCHMARKS.md, "drift tracking on
/// live lines"). At 0.5 lines/s and slower the gain is [`MAX_DRIFT_GAIN`] either way.
pub const LIVE_DRIFT_TIME_CONSTANT_S: f64 = 4.0;

/// The time constant of the live correction of the offset within a line, s, on
/// lines of a second and longer: the sensor's noise averaged over this long, against
/// the wander that moves the scanner meanwhile. An eighth of a second averages 12 500
/// readings at 100 kHz (0.6 nm of a 100 nm sensor) while the default wander moves the
/// scanner by about 0.6 nm.
pub const LIVE_TIME_CONSTANT_S: f64 = 0.125;

/// The live correction's time constant on lines shorter than a second, s: a quarter
/// (0.45 nm of the sensor's noise). There the wander moves the scanner by less within
/// a line, and what the live loop passes of the sensor's noise was most of the
/// image's: it wanders the live offset within the line, so it moves each half's
/// offset and slope from line to line (on a 2 lines/s first frame on
/// Prandtl–Ishlinskii at 1 µm, the lines' offsets and slopes made 0.87 of its
/// 0.97 nm of noise). At 2 lines/s a quarter took the first frames over 0.5–2 µm from
/// 1.005–1.07 nm of noise (1 nm asked) to 0.94–0.97, and the steady states' 0.62–0.83
/// to 0.52–0.69, on both plants; the first frames' RMS × 1.03 and × 1.11 (within
/// their targets). On lines of a second and longer it was worse both ways: at 0.25
/// and 0.5 lines/s RMS × 1.07–1.18 and noise × 1.03–1.08, at 1 line/s RMS × 1.04–1.10
/// (BENCHMARKS.md, the thirteenth session).
pub const SHORT_LIVE_TIME_CONSTANT_S: f64 = 0.25;

/// The live time constant of `line`: [`SHORT_LIVE_TIME_CONSTANT_S`] on lines shorter
/// than a second, else [`LIVE_TIME_CONSTANT_S`].
pub fn live_time_constant_s(line: &ScanLine) -> f64 {
    if line.period_s() < 1.0 {
        SHORT_LIVE_TIME_CONSTANT_S
    } else {
        LIVE_TIME_CONSTANT_S
    }
}

/// The live correction runs on lines at least this long, s (2 lines/s and slower).
/// On faster lines the correction between lines is already closer to the scanner
/// than the live one's own noise (BENCHMARKS.md); at 2 lines/s without it the steady
/// state's RMS went up to × 2 (Bouc–Wen 0.5 µm 2.24 → 4.43 nm).
pub const LIVE_MIN_LINE_S: f64 = 0.5;

/// The lead-in, in lines, of a frame whose tracker starts without a drift rate (the
/// first frame on a line, or the first after a park or a long pause), on lines not
/// corrected live ([`corrects_live`]: faster than 2 lines/s), at least (a longer
/// `lead_in_cycles` is kept, and learns the rate over all its lines). Over these lines the tracker learns the drift's offset and rate
/// ([`DriftTracker::learning_rate_in_lead_in`]), so that the image begins on the
/// rate instead of learning it over its own first tens of lines: a scanner just
/// moved to its line creeps at tens of nanometres a second (a first image at 2 µm
/// and 10 lines/s on the Prandtl–Ishlinskii scanner with creep started 18 nm off and
/// drifted 16 nm further before its tracker caught up: 28.8 nm RMS; with this
/// lead-in 9.5). Six lines measured better again at 10 lines/s, but their two more
/// lines would take the first frame's learning past 5 % of a 256-line frame
/// (BENCHMARKS.md, "The first frame's drift rate").
pub const RATE_LEAD_IN_LINES: usize = 4;

/// The prior of the drift's rate that a lead-in learns from: creep of this much per
/// decade of time since the scanner moved to its line, µm, so a rate of
/// `c / (ln 10 · t)` at `t` after the move (43 nm/s a second after it). Piezos creep
/// by 1–2 % of a move per decade; a move to a line is of the order of 10 µm. (The
/// simulator's drift creeps by as much, 0.1 µm a decade from its start: on it the
/// prior is the truth's scale; 0.3 and 1 µm measured worse at 40 lines/s.)
pub const CREEP_PRIOR_UM_PER_DECADE: f64 = 0.1;

/// The prior of the drift's offset at a lead-in's start, µm: what a refinement
/// leaves, tens of nanometres (the filter takes the first lines' offsets almost
/// whole whatever it is, as long as it is well above a line's measurement noise).
const OFFSET_PRIOR_UM: f64 = 0.1;

/// The readings of a half line, as far as how well they measure its offset: their
/// number and the sum of their neighbours' squared differences.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Scatter {
    /// Readings.
    n: usize,
    /// Σ (eₖ − eₖ₋₁)².
    differences: f64,
    /// The last reading.
    last: f64,
}

impl Scatter {
    fn push(&mut self, e: f64) {
        if self.n > 0 {
            self.differences += (e - self.last).powi(2);
        }
        self.last = e;
        self.n += 1;
    }

    /// The variance of the readings' mean, µm²: the sensor's noise variance over
    /// their number, the noise taken from neighbours' differences (half their mean
    /// square), which the line's own shape, slope and offset (slow against a sample)
    /// do not reach. It assumes the noise is white at the sample rate, as the
    /// simulator's is; a sensor whose noise is correlated over neighbouring samples
    /// measures the offset less well than this says.
    fn offset_variance(&self) -> f64 {
        if self.n < 3 {
            return f64::INFINITY;
        }
        let n = self.n as f64;
        self.differences / (2.0 * (n - 1.0)) / n
    }
}

/// A lead-in's estimate of the drift: a Kalman filter of its offset and its rate per
/// line (µm, µm a line), the rate falling as creep's from line to line. Its gains
/// are the tracker's `α` and `β` on the lead-in's lines.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LeadInFilter {
    /// The covariance of (offset, rate), µm², µm²/line, µm²/line².
    p: [[f64; 2]; 2],
}

impl LeadInFilter {
    /// A filter knowing only the priors: the offset within [`OFFSET_PRIOR_UM`], the
    /// rate within `rate_prior_um` a line.
    fn new(rate_prior_um: f64) -> Self {
        Self {
            p: [[OFFSET_PRIOR_UM.powi(2), 0.0], [0.0, rate_prior_um.powi(2)]],
        }
    }

    /// Folds in a line's offset, measured with variance `r_um2`, and carries the
    /// estimate to the next line (the rate scaled by `decay`). Returns the gains on
    /// the measured offset: `(α, β)`, the offset's and the rate's.
    fn update(&mut self, r_um2: f64, decay: f64) -> (f64, f64) {
        let [[p00, p01], [p10, p11]] = self.p;
        // A reading without noise measures the offset exactly, but a variance of
        // zero would end in 0/0 once the offset is known.
        let s = p00 + r_um2.max(f64::MIN_POSITIVE);
        let (alpha, beta) = (p00 / s, p10 / s);
        // (I − K·H)·P, H = [1, 0].
        let u = [
            [(1.0 - alpha) * p00, (1.0 - alpha) * p01],
            [p10 - beta * p00, p11 - beta * p01],
        ];
        // F·P·Fᵀ, F = [[1, d], [0, d]]: offset' = offset + rate', rate' = d·rate.
        let d = decay;
        let a = u[0][0] + d * (u[0][1] + u[1][0]) + d * d * u[1][1];
        let b = d * (u[0][1] + d * u[1][1]);
        let c = d * d * u[1][1];
        self.p = [[a, b], [b, c]];
        (alpha, beta)
    }

    /// Carries the estimate over a line that measured nothing (a dropout).
    fn skip(&mut self, decay: f64) {
        self.update(f64::INFINITY, decay);
    }
}

/// The fewest image lines folded in from which [`DriftTracker::image_drift`] is
/// taken.
pub const MIN_DRIFT_LINES: usize = 4;

/// Whether a tracker of `line` also corrects the common offset live, within the line:
/// lines of at least [`LIVE_MIN_LINE_S`].
pub fn corrects_live(line: &ScanLine) -> bool {
    line.period_s() >= LIVE_MIN_LINE_S
}

/// The per-half offset and slope of a drive correction, V: `a + b·u`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HalfCorrection {
    /// Offset, V.
    pub offset_v: f64,
    /// Slope over `u`, V.
    pub slope_v: f64,
}

impl HalfCorrection {
    /// The correction at `u`, V.
    pub fn at(&self, u: f64) -> f64 {
        self.offset_v + self.slope_v * u
    }
}

/// Tracks the slow drift of an open-loop drive over the lines of a frame.
#[derive(Debug, Clone)]
pub struct DriftTracker {
    /// The scan line.
    line: ScanLine,
    /// The reference over one line, µm.
    reference: Vec<f64>,
    /// Least-squares sums of the line being read, per half: Σe, Σe·u, n.
    sums: [(f64, f64, usize); 2],
    /// The scatter of the line's readings, per half: how well it measures the
    /// offset.
    noise: [Scatter; 2],
    /// Σu² over a half's phases (the same for both halves).
    uu: f64,
    /// The drive's sensitivity over the scan (range over drive span), µm/V.
    sensitivity_um_per_v: f64,
    /// The correction in force, per half.
    correction: [HalfCorrection; 2],
    /// Its rate of change, per line: creep and warm-up drift at a rate that changes
    /// slowly, so a tracker of the rate follows them without the lag of a plain
    /// integral action (an alpha-beta tracker). The offset's rate is one for both
    /// halves (drift moves the whole loop), V a line.
    offset_rate_v: f64,
    /// The slope's rate, per half, V a line.
    slope_rate_v: [f64; 2],
    /// Lines whose error was folded in.
    lines: usize,
    /// Whether the image has begun: from then on only the steady gain, so that the
    /// image's lines are not moved by the running mean's large first steps.
    imaging: bool,
    /// The live correction's gain per reading, V/µm (0: none on this line; always
    /// finite).
    live_gain: f64,
    /// The live correction in force, V: common to both halves.
    live_v: f64,
    /// The image's lines ended so far, dropouts included.
    image_lines_ended: usize,
    /// The whole correction in force after each of the image's lines folded in, per
    /// half, with the number of image lines ended by then.
    image_lines: Vec<(usize, [HalfCorrection; 2])>,
    /// Whether the lead-in learns the rate as well as the offset.
    learns_rate: bool,
    /// Its filter of the offset and the rate, from its first line.
    lead_in: Option<LeadInFilter>,
    /// The time since the scanner moved to the line at the start of the line being
    /// read, s: the rate then falls as creep's does, one over that time. `None`:
    /// the rate is held from line to line.
    since_move_s: Option<f64>,
}

impl DriftTracker {
    /// A tracker for `line` driven with `sensitivity_um_per_v` (the fit's average
    /// slope: what a learning step corrects by).
    pub fn new(line: &ScanLine, sensitivity_um_per_v: f64) -> Self {
        let half = line.half_samples();
        let uu = (0..half).map(|j| line.phase(j).powi(2)).sum();
        Self {
            line: *line,
            reference: line.reference_line(),
            sums: [(0.0, 0.0, 0); 2],
            noise: [Scatter::default(); 2],
            uu,
            sensitivity_um_per_v,
            correction: [HalfCorrection::default(); 2],
            offset_rate_v: 0.0,
            slope_rate_v: [0.0; 2],
            lines: 0,
            imaging: false,
            live_gain: Some(
                1.0 / (line.sample_rate_hz() * live_time_constant_s(line) * sensitivity_um_per_v),
            )
            .filter(|g| g.is_finite() && corrects_live(line))
            .unwrap_or(0.0),
            live_v: 0.0,
            image_lines_ended: 0,
            image_lines: Vec::new(),
            learns_rate: false,
            lead_in: None,
            since_move_s: None,
        }
    }

    /// The tracker of a frame that starts without a drift rate and leads in for at
    /// least [`RATE_LEAD_IN_LINES`]: over the lead-in it learns the drift's offset
    /// and rate with a Kalman filter instead of a running mean of the offset alone
    /// (whose weights `1/(n + 2)`, the first line at half, then hold only for the
    /// slope): the offset's prior (0.1 µm), the rate's that of creep of
    /// [`CREEP_PRIOR_UM_PER_DECADE`] at the time since the move
    /// ([`Self::set_time_since_move`]; a line period when not given), each line's
    /// offset measured to the sensor's noise over the readings' number (the noise
    /// from neighbours' differences). Where the lines measure the offset well (many
    /// readings a line) its gains are a least-squares line's through the lines'
    /// offsets, the first line taken almost whole; where they do not (40 lines/s: a
    /// line's offset is known to 2–3 nm) they fall towards the prior. The slope keeps
    /// the running mean (warm-up changes it over minutes, and a line measures it √3
    /// times less well). The lead-in is not imaged, so its large early steps move no
    /// image line; the image then starts from the offset and the rate at the steady
    /// gains. The gains assume the scanner answers a drive offset by the fit's average
    /// slope; one that answers more (a hysteretic loop shifted whole) takes each step
    /// by more, and the filter's later lines take the overshoot back.
    #[must_use]
    pub fn learning_rate_in_lead_in(mut self) -> Self {
        self.learns_rate = true;
        self
    }

    /// The scanner moved to its line `since_move_s` before the first line this
    /// tracker reads (set before that line): a piezo's creep after a move runs as the
    /// logarithm of the time since, so its rate falls as one over that time, and the
    /// rate learned is carried from each line to the next scaled so (in every frame
    /// that knows when it moved). Long after the move the scale goes to one (warm-up,
    /// whose rate changes over minutes, then keeps its rate). A time that is not
    /// finite is ignored; one below half a line period (a line just moved to) counts
    /// as half a period (creep's law, `log(1 + t/τ)`, is not singular at the move).
    pub fn set_time_since_move(&mut self, since_move_s: f64) {
        let p = self.line.period_s();
        self.since_move_s = Some(since_move_s)
            .filter(|t| t.is_finite())
            .map(|t| t.max(0.5 * p));
    }

    /// The lead-in filter's prior: the offset within [`OFFSET_PRIOR_UM`], the rate
    /// that of creep of [`CREEP_PRIOR_UM_PER_DECADE`] at the first line's middle
    /// after the move (a line period when not known).
    fn lead_in_prior(&self) -> LeadInFilter {
        let p = self.line.period_s();
        let t = self.since_move_s.map_or(p, |t| t + 0.5 * p);
        let rate_um_per_s = CREEP_PRIOR_UM_PER_DECADE / (std::f64::consts::LN_10 * t);
        LeadInFilter::new(rate_um_per_s * p)
    }

    /// The tracker of a sensor that lags the position by `sensor_lag_s` (a
    /// first-order sensor of bandwidth `f`: `1/(2πf)`): each reading is compared
    /// with the reference as it was that long before, so that the scanner, not its
    /// sensor, is kept on the reference (the trace and the retrace would otherwise be
    /// moved apart by twice the scan's speed times the lag).
    #[must_use]
    pub fn sensed_with_lag(mut self, sensor_lag_s: f64) -> Self {
        self.reference = self.line.lagged_reference_line(sensor_lag_s.max(0.0));
        self
    }

    /// Records sample `k`'s reading of the line being driven (`None`: none).
    #[inline]
    pub fn push(&mut self, k: usize, reading_um: Option<f64>) {
        let Some(r) = reading_um.filter(|r| r.is_finite()) else {
            return;
        };
        let (half, j) = self.line.locate(k);
        let u = self.line.phase(j);
        let e = self.reference[k] - r;
        // Between lines, the error as it would have been without the live offset:
        // the correction between lines learns the whole drift, the live one's share
        // included, and takes it over from the live one at the line's end.
        let before_live = e + self.sensitivity_um_per_v * self.live_v;
        self.live_v += self.live_gain * e;
        let e = before_live;
        let h = half_index(half);
        let s = &mut self.sums[h];
        s.0 += e;
        s.1 += e * u;
        s.2 += 1;
        self.noise[h].push(e);
    }

    /// Ends the line: folds its offsets and slopes into the correction (a line with
    /// fewer than nine tenths of its readings on either half is left out: a dropout).
    pub fn end_line(&mut self) {
        let half = self.line.half_samples();
        // A running mean over the first lines (the slope's only, where the lead-in
        // learns the rate; the first line at half weight: it may
        // still settle from the move to the line), then the integral action.
        let time_constant_s = if self.is_live() {
            LIVE_DRIFT_TIME_CONSTANT_S
        } else {
            DRIFT_TIME_CONSTANT_S
        };
        let most = if self.is_live() {
            MAX_DRIFT_GAIN
        } else {
            MAX_FAST_LINE_DRIFT_GAIN
        };
        let steady = (self.line.period_s() / time_constant_s).min(most);
        let per_line = if self.imaging {
            steady
        } else {
            (1.0 / (self.lines as f64 + 2.0)).max(steady)
        };
        let full = |s: &(f64, f64, usize)| s.2 * 10 >= half * 9;
        let offset = |s: &(f64, f64, usize)| s.0 / s.2 as f64;
        // The phases are symmetric about 0 (to within one sample), so the slope
        // decouples from the offset.
        let slope = |s: &(f64, f64, usize)| s.1 / self.uu * half as f64 / s.2 as f64;
        let [f, b] = &self.sums;
        // What the rate learned on this line is over the next: creep's, falling as
        // one over the time since the move (from this line's middle to the next's).
        let decay = self.since_move_s.map_or(1.0, |t| {
            let p = self.line.period_s();
            (t + 0.5 * p) / (t + 1.5 * p)
        });
        if self.learns_rate && !self.imaging && self.lead_in.is_none() {
            self.lead_in = Some(self.lead_in_prior());
        }
        let measured = full(f) && full(b);
        let filtered = match &mut self.lead_in {
            Some(filter) if !self.imaging && measured => {
                let r = 0.5 * (self.noise[0].offset_variance() + self.noise[1].offset_variance());
                Some(filter.update(r, decay))
            }
            Some(filter) if !self.imaging => {
                filter.skip(decay);
                None
            }
            _ => None,
        };
        // The filter's gains are the offset's; the slope (a half's span, which
        // warm-up changes over minutes and a line measures √3 times less well) keeps
        // the running mean, without a rate, over the lead-in.
        let slope_per_line = per_line;
        let per_line = filtered.map_or(per_line, |(alpha, _)| alpha);
        let gain = per_line / self.sensitivity_um_per_v;
        let slope_gain = slope_per_line / self.sensitivity_um_per_v;
        if gain.is_finite() && full(f) && full(b) {
            let (of, ob) = (offset(f), offset(b));
            let (sf, sb) = (slope(f), slope(b));
            // The rate follows at the critically damped alpha-beta gain in the image,
            // at the least-squares gain over a lead-in that learns it; a lead-in that
            // does not takes out a constant offset by its running mean.
            let beta = match filtered {
                _ if self.imaging => per_line * per_line / (2.0 - per_line),
                Some((_, beta)) => beta,
                None => 0.0,
            };
            let k = beta / self.sensitivity_um_per_v;
            let slope_k = if self.imaging { k } else { 0.0 };
            let mut taken_over = 0.0;
            // Drift (creep, warm-up, wander) moves the whole loop, both halves alike:
            // the offset's rate learns from their common offset. What differs
            // between the halves is the loop's shape, which drift does not change
            // line by line (what the refinement left, a half's settling after a
            // step): each half's offset takes it out, and no rate is made of it.
            // Rates learned half by half had each half's noise, and carried a
            // difference between the halves on into the image, where it grew line
            // by line into a step at the turnarounds (0.5 µm at 40 lines/s,
            // Prandtl–Ishlinskii, first frame, with the two-stall rule: 28.1 nm
            // RMS, the trace's shape 18 → 31 nm over 16 lines; with the common
            // rate 13.2 nm, the shape steady; BENCHMARKS.md, the thirteenth
            // session).
            self.offset_rate_v = decay * (self.offset_rate_v + k * 0.5 * (of + ob));
            for (i, (o, s)) in [(of, sf), (ob, sb)].into_iter().enumerate() {
                self.slope_rate_v[i] = decay * (self.slope_rate_v[i] + slope_k * s);
                self.correction[i].offset_v += gain * o + self.offset_rate_v;
                self.correction[i].slope_v += slope_gain * s + self.slope_rate_v[i];
                taken_over += 0.5 * gain * o;
            }
            // The live offset is an estimate of what the correction between lines
            // had left (it measures the error as it would have been without it): the
            // share of it that correction now takes over, the live one gives up. The
            // rate's share is what drift will add on the next line, which the live
            // offset has not seen.
            if self.is_live() {
                self.live_v -= taken_over;
            }
            self.lines += 1;
            if self.imaging {
                let c = [Half::Forward, Half::Backward].map(|h| self.total_correction(h));
                self.image_lines.push((self.image_lines_ended + 1, c));
            }
        } else {
            // A dropout: the rate still slows as creep's over the line it missed (the
            // correction itself stays where it was, as it always has).
            self.offset_rate_v *= decay;
            for r in &mut self.slope_rate_v {
                *r *= decay;
            }
        }
        if self.imaging {
            self.image_lines_ended += 1;
        }
        if let Some(t) = &mut self.since_move_s {
            *t += self.line.period_s();
        }
        self.sums = [(0.0, 0.0, 0); 2];
        self.noise = [Scatter::default(); 2];
    }

    /// The image begins: from now on the steady gain only (the running mean is for
    /// the lines before it).
    pub fn begin_image(&mut self) {
        self.imaging = true;
    }

    /// The correction in force for `half`.
    pub fn correction(&self, half: Half) -> HalfCorrection {
        self.correction[half_index(half)]
    }

    /// The live correction in force, V, added to every sample driven from now on
    /// (0 on lines too short for it).
    pub fn live_v(&self) -> f64 {
        self.live_v
    }

    /// Whether this line is corrected live as well as between lines.
    pub fn is_live(&self) -> bool {
        self.live_gain > 0.0
    }

    /// The whole correction in force for `half`, the live offset included.
    pub fn total_correction(&self, half: Half) -> HalfCorrection {
        let c = self.correction(half);
        HalfCorrection {
            offset_v: c.offset_v + self.live_v,
            slope_v: c.slope_v,
        }
    }

    /// Lines folded in so far.
    pub fn lines(&self) -> usize {
        self.lines
    }

    /// The scanner's drift over the whole image, per half, as the correction measured
    /// it: its change over the image's second half (the live offset included), at
    /// that rate over all the image's lines. The first half is left out: there the
    /// correction also takes out what the drive was off by when the image began (the
    /// part of a large offset a learning step leaves, and the hysteresis settling
    /// after the prescan's loop), which is not drift and does not last to the next
    /// frame. The rate is per image line ended (a dropout's line counts, though it
    /// was not folded in). Zero with fewer than [`MIN_DRIFT_LINES`] image lines
    /// folded in: on so few the second half is still the frame's start.
    pub fn image_drift(&self, half: Half) -> HalfCorrection {
        self.measured_drift(half)
            .map_or_else(HalfCorrection::default, |(d, _)| d)
    }

    /// [`Self::image_drift`] where it was measured (at least [`MIN_DRIFT_LINES`]
    /// image lines folded in, spanning the image's second half), with the number of
    /// image lines it is over.
    fn measured_drift(&self, half: Half) -> Option<(HalfCorrection, usize)> {
        let n = self.image_lines_ended;
        if self.image_lines.len() < MIN_DRIFT_LINES {
            return None;
        }
        let (&(i_end, end), &(i_mid, then)) = (
            self.image_lines.last()?,
            self.image_lines.iter().find(|(i, _)| 2 * i >= n)?,
        );
        if i_end <= i_mid {
            return None;
        }
        let h = half_index(half);
        let over_image = n as f64 / (i_end - i_mid) as f64;
        Some((
            HalfCorrection {
                offset_v: over_image * (end[h].offset_v - then[h].offset_v),
                slope_v: over_image * (end[h].slope_v - then[h].slope_v),
            },
            n,
        ))
    }

    /// The scanner's drift per image line, per half: [`Self::image_drift`] over the
    /// image's lines, or `None` where it was not measured (fewer than
    /// [`MIN_DRIFT_LINES`] image lines folded in). What the next frame of the same
    /// line starts its rate from ([`Self::start_rate`]).
    pub fn image_rate(&self, half: Half) -> Option<HalfCorrection> {
        let (d, n) = self.measured_drift(half)?;
        let n = n as f64;
        Some(HalfCorrection {
            offset_v: d.offset_v / n,
            slope_v: d.slope_v / n,
        })
    }

    /// The rate of change in force, per line (forward and backward halves).
    pub fn rate(&self) -> [HalfCorrection; 2] {
        self.slope_rate_v.map(|slope_v| HalfCorrection {
            offset_v: self.offset_rate_v,
            slope_v,
        })
    }

    /// Starts the rate of change from `rate` (per line, forward and backward halves)
    /// instead of from zero: the drift a previous frame of the same line measured
    /// ([`Self::image_rate`]). Creep and warm-up change their rate over minutes, so
    /// the frame's first lines follow them at once instead of after the tens of lines
    /// the rate takes to learn from nothing; the rate is then learned on from there.
    /// The offset's rate is one for both halves (their mean: the halves' offsets
    /// measured over the image differ by what each took of its own offset), the
    /// slope's stays per half. Non-finite rates are ignored.
    pub fn start_rate(&mut self, rate: [HalfCorrection; 2]) {
        if rate
            .iter()
            .all(|r| r.offset_v.is_finite() && r.slope_v.is_finite())
        {
            self.offset_rate_v = 0.5 * (rate[0].offset_v + rate[1].offset_v);
            self.slope_rate_v = rate.map(|r| r.slope_v);
        }
    }

    /// `fit` with the image's drift ([`Self::image_drift`]) folded into its
    /// polynomials (offset and slope per half): `fit` as the scanner needed it at the
    /// image's end, when `fit` is the drive this tracker corrected.
    pub fn folded_into(&self, fit: &Fit) -> Fit {
        let fold = |p: &Polynomial, c: HalfCorrection| {
            let mut coefficients = p.coefficients.clone();
            if coefficients.len() < 2 {
                coefficients.resize(2, 0.0);
            }
            coefficients[0] += c.offset_v;
            coefficients[1] += c.slope_v;
            Polynomial { coefficients }
        };
        Fit {
            forward: fold(&fit.forward, self.image_drift(Half::Forward)),
            backward: fold(&fit.backward, self.image_drift(Half::Backward)),
            continuous: fit.continuous,
        }
    }

    /// `base` (one line of drive, V) with the correction in force added, into `out`.
    pub fn apply(&self, base: &[f64], out: &mut [f64]) {
        for (k, (o, b)) in out.iter_mut().zip(base).enumerate() {
            let (half, j) = self.line.locate(k);
            *o = b + self.correction(half).at(self.line.phase(j));
        }
    }
}

fn half_index(half: Half) -> usize {
    match half {
        Half::Forward => 0,
        Half::Backward => 1,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scanner_on_the_reference_read_through_a_lagging_sensor_is_left_where_it_is() {
        // The oracle: a scanner exactly on the reference, read through a sensor that
        // lags it by 20 µs (its reading at sample k is the reference 20 µs before,
        // two samples at 100 kHz). A tracker told the lag corrects nothing; one not
        // told sees the trace behind and the retrace ahead by the speed times the lag
        // (18 µm at 40 lines/s: 1440 µm/s, 28.8 nm) and moves the halves apart.
        let line = ScanLine::new(100_000.0, 40.0, 10.0, 18.0).unwrap();
        let read = line.lagged_reference_line(2e-5);
        let reference = line.reference_line();
        assert!((read[100] - reference[98]).abs() < 1e-12);
        let run = |tracker: DriftTracker| {
            let mut tracker = tracker;
            tracker.begin_image();
            for _ in 0..4 {
                for (k, r) in read.iter().enumerate() {
                    tracker.push(k, Some(*r));
                }
                tracker.end_line();
            }
            [Half::Forward, Half::Backward].map(|h| tracker.correction(h).offset_v)
        };
        let [f, b] = run(DriftTracker::new(&line, 0.1).sensed_with_lag(2e-5));
        assert!(f.abs() < 1e-9 && b.abs() < 1e-9, "{f} {b}");
        let [f, b] = run(DriftTracker::new(&line, 0.1));
        // Driven up on the trace (the sensor reads it behind), down on the retrace.
        assert!(
            f > 0.0 && b < 0.0 && (f + b).abs() < 1e-6 * f.abs().max(1.0),
            "{f} {b}"
        );
    }

    #[test]
    fn a_linear_scanner_that_drifts_is_followed_by_the_correction() {
        // x = 0.1·(v + drift) with the drift growing 0.2 V a line in offset and the
        // gain falling: the tracker's correction must follow it to within what an
        // integral action of gain 0.25 lags behind a ramp (drift per line / gain).
        let line = ScanLine::new(100_000.0, 1.0, 10.0, 18.0).unwrap(); // 100 000 samples
        let reference = line.reference_line();
        let base: Vec<f64> = reference.iter().map(|r| r / 0.1).collect();
        let mut tracker = DriftTracker::new(&line, 0.1);
        tracker.begin_image();
        let mut drive = base.clone();
        let mut last_error = f64::NAN;
        for l in 0..40 {
            let drift_v = -0.2 * l as f64;
            let mut worst: f64 = 0.0;
            for (k, v) in drive.iter().enumerate() {
                // The live offset (a 1 s line has one) rides on the table, as the
                // device drives it.
                let x = 0.1 * (v + tracker.live_v() + drift_v);
                worst = worst.max((x - reference[k]).abs());
                tracker.push(k, Some(x));
            }
            tracker.end_line();
            tracker.apply(&base, &mut drive);
            last_error = worst;
        }
        // A ramp of 0.02 µm a line, followed with gain 0.25 (a 1 s line is also
        // corrected live: its period over LIVE_DRIFT_TIME_CONSTANT_S) and its rate
        // (and the live offset): after it settles the correction keeps up with the
        // ramp, within a tenth of one line's step (a plain integral action lags by
        // 0.02 µm·(1/0.25 − 1)).
        assert!(last_error < 0.002, "error {last_error} µm");
        assert_eq!(tracker.lines(), 40);
        // No drift, no correction: a tracker of an exact scanner adds nothing.
        let mut still = DriftTracker::new(&line, 0.1);
        for (k, v) in base.iter().enumerate() {
            still.push(k, Some(0.1 * v));
        }
        still.end_line();
        let c = still.correction(Half::Forward);
        assert!(c.offset_v.abs() < 1e-9 && c.slope_v.abs() < 1e-9, "{c:?}");
    }

    #[test]
    fn a_rate_started_from_the_last_frames_follows_a_ramp_from_the_first_line() {
        // 10 lines/s (no live offset), an exact scanner x = 0.1·(v + offset(t)) whose
        // offset falls at a constant 0.02 V a line (2 nm a line: creep seconds after
        // a move). A first frame measures the rate over its image; a second frame's
        // tracker started from it keeps the lines on the ramp from the first, where a
        // tracker started from no rate lags by up to the ramp over the tens of lines
        // its rate takes to learn.
        let line = ScanLine::new(100_000.0, 10.0, 1.0, 14.1).unwrap();
        let per_line_v = 0.02;
        let period = line.period_s();
        let ramp = |t: f64| -per_line_v * t / period;
        let lines = 16;
        let mut first = DriftTracker::new(&line, 0.1);
        first.begin_image();
        drive(&mut first, &line, lines, 0.1, ramp);
        // The rate measured over the image's second half: the correction's, which
        // started from rest and is still closing its lag behind the ramp, so it moves
        // somewhat faster than the ramp there (the alpha-beta's rate overshoots a
        // ramp from rest: 1.2 of it at a gain of 0.2 a line): within a quarter of the
        // ramp's; no slope.
        for half in [Half::Forward, Half::Backward] {
            let r = first.image_rate(half).expect("measured over 16 lines");
            assert!(
                (0.8 * per_line_v..=1.25 * per_line_v).contains(&r.offset_v),
                "{half:?}: {r:?}"
            );
            assert!(r.slope_v.abs() < 0.05 * per_line_v, "{half:?}: {r:?}");
        }
        // Each line's mean error, µm, of a frame whose offset starts where the
        // correction does (the carried fit folds the offset in; the rate is what is
        // left).
        let mean_errors = |tracker: &mut DriftTracker| -> Vec<f64> {
            line_means(&drive(tracker, &line, lines, 0.1, ramp), &line)
        };
        let mut fresh = DriftTracker::new(&line, 0.1);
        fresh.begin_image();
        let from_nothing = worst(&mean_errors(&mut fresh));
        let mut started = DriftTracker::new(&line, 0.1);
        started.begin_image();
        let exact = HalfCorrection {
            offset_v: per_line_v,
            slope_v: 0.0,
        };
        started.start_rate([exact; 2]);
        let from_rate = worst(&mean_errors(&mut started));
        // Started from the rate the first frame measured: between the two.
        let mut measured = DriftTracker::new(&line, 0.1);
        measured.begin_image();
        measured.start_rate([Half::Forward, Half::Backward].map(|h| first.image_rate(h).unwrap()));
        let from_measured = worst(&mean_errors(&mut measured));
        // Started: half a line's own drift, 1 nm (the correction steps once a line,
        // the ramp moves on through it: the line's mean is half a step behind), the
        // first line's included, on which no correction is yet in force. From
        // nothing: the lag of an integral action of gain 0.2 a line builds to three
        // steps. From the measured rate, most of the way to the exact one.
        let step_um = 0.1 * per_line_v;
        assert!(from_rate <= 0.55 * step_um, "{from_rate} µm");
        assert!(from_nothing > 3.0 * step_um, "{from_nothing} µm");
        assert!(
            from_measured < 0.25 * from_nothing,
            "{from_measured} µm against {from_nothing} µm"
        );
        // Three image lines do not measure a rate.
        let mut short = DriftTracker::new(&line, 0.1);
        short.begin_image();
        drive(&mut short, &line, MIN_DRIFT_LINES - 1, 0.1, ramp);
        assert_eq!(short.image_rate(Half::Forward), None);
        // A rate that is not finite is not taken.
        let mut guarded = DriftTracker::new(&line, 0.1);
        guarded.start_rate([
            HalfCorrection {
                offset_v: f64::NAN,
                slope_v: 0.0,
            },
            HalfCorrection::default(),
        ]);
        assert_eq!(guarded.rate(), [HalfCorrection::default(); 2]);
    }

    #[test]
    fn the_image_drift_is_the_drifts_rate_over_the_image_and_not_a_starting_offset() {
        // 4 lines/s (no live offset), an exact scanner x = 0.1·(v + offset(t)).
        let line = ScanLine::new(100_000.0, 4.0, 10.0, 18.0).unwrap();
        let lines = 40;
        let image_s = lines as f64 * line.period_s();
        // A drift of −0.05 V/s: over the image the drive must gain 0.05 V/s × 10 s =
        // 0.5 V, whatever the tracker lagged behind at its start.
        let mut tracker = DriftTracker::new(&line, 0.1);
        tracker.begin_image();
        drive(&mut tracker, &line, lines, 0.1, |t| -0.05 * t);
        for half in [Half::Forward, Half::Backward] {
            let d = tracker.image_drift(half);
            assert!(
                (d.offset_v - 0.05 * image_s).abs() < 0.02 * 0.05 * image_s,
                "{d:?}"
            );
            assert!(d.slope_v.abs() < 1e-3, "{d:?}");
        }
        // A drive 0.1 V off from the start, no drift: the correction takes it out
        // (it is in force at the end), but it is not drift. The rate's tracker still
        // rings off it in the image's second half: at most a fifth of it is taken for
        // drift (the whole correction would take all of it).
        let mut tracker = DriftTracker::new(&line, 0.1);
        tracker.begin_image();
        drive(&mut tracker, &line, lines, 0.1, |_| 0.1);
        let whole = tracker.total_correction(Half::Forward);
        assert!((whole.offset_v + 0.1).abs() < 1e-3, "{whole:?}");
        let d = tracker.image_drift(Half::Forward);
        assert!(d.offset_v.abs() < 0.2 * 0.1, "{d:?}");
        // Folded into a fit, the drift adds to its offset (and slope) per half; a fit
        // of order 0 grows a slope term.
        let fit = Fit {
            forward: Polynomial {
                coefficients: vec![50.0],
            },
            backward: Polynomial {
                coefficients: vec![50.0, -40.0, 1.0],
            },
            continuous: true,
        };
        let mut drifting = DriftTracker::new(&line, 0.1);
        drifting.begin_image();
        drive(&mut drifting, &line, lines, 0.1, |t| -0.05 * t);
        let folded = drifting.folded_into(&fit);
        let (f, b) = (
            drifting.image_drift(Half::Forward),
            drifting.image_drift(Half::Backward),
        );
        assert_eq!(
            folded.forward.coefficients,
            vec![50.0 + f.offset_v, f.slope_v]
        );
        assert_eq!(
            folded.backward.coefficients,
            vec![50.0 + b.offset_v, -40.0 + b.slope_v, 1.0]
        );
        // Driven, the folded fit is the fit plus the tracker's own correction's form
        // (`a + b·u` at each sample's phase), sample for sample.
        let (before, after) = (fit.drive_line(&line), folded.drive_line(&line));
        for (k, (x, y)) in before.iter().zip(&after).enumerate() {
            let (half, j) = line.locate(k);
            let expected = drifting.image_drift(half).at(line.phase(j));
            assert!((y - x - expected).abs() < 1e-9, "sample {k}");
        }
        // Too few image lines: no drift is taken from them.
        let mut short = DriftTracker::new(&line, 0.1);
        short.begin_image();
        drive(&mut short, &line, MIN_DRIFT_LINES - 1, 0.1, |t| -0.05 * t);
        assert_eq!(short.image_drift(Half::Forward), HalfCorrection::default());
        // Before the image, nothing is drift.
        let lead_in = DriftTracker::new(&line, 0.1);
        assert_eq!(
            lead_in.image_drift(Half::Forward),
            HalfCorrection::default()
        );
    }

    #[test]
    fn in_the_image_a_line_corrects_its_period_over_the_time_constant_up_to_a_quarter_and_live_lines_over_four_seconds()
     {
        // The scanner reads 1 % short about the line's centre (a slope error of
        // 0.01·9u µm forward, 0.09/0.1 = 0.9 V of slope at full weight); one image
        // line corrects it by the alpha-beta's gains, g + g²/(2 − g), with g the line
        // period over the time constant: 0.5 s on a 10 lines/s line (no live
        // offset), capped at a quarter on a 4 lines/s one; 4 s on a 1 line/s line
        // (live).
        for (rate_hz, g, live) in [
            (10.0, 0.1 / DRIFT_TIME_CONSTANT_S, false),
            (4.0, MAX_FAST_LINE_DRIFT_GAIN, false),
            (1.0, 1.0 / LIVE_DRIFT_TIME_CONSTANT_S, true),
        ] {
            let line = ScanLine::new(100_000.0, rate_hz, 10.0, 18.0).unwrap();
            let reference = line.reference_line();
            let mut t = DriftTracker::new(&line, 0.1);
            assert_eq!(t.is_live(), live);
            t.begin_image();
            for (k, r) in reference.iter().enumerate() {
                t.push(k, Some(10.0 + 0.99 * (r - 10.0)));
            }
            t.end_line();
            assert!(g < 0.25 + 1e-12, "{g}");
            let expected = 0.9 * (g + g * g / (2.0 - g));
            let f = t.correction(Half::Forward);
            assert!(
                (f.slope_v - expected).abs() < 0.01 * expected,
                "{rate_hz} lines/s: {f:?}, expected a slope of {expected} V"
            );
        }
    }

    #[test]
    fn a_known_slope_is_measured_as_a_slope() {
        // The scanner reads 1 % short of the reference about the line's centre: the
        // correction is a slope, with no offset.
        let line = ScanLine::new(100_000.0, 100.0, 10.0, 18.0).unwrap();
        let reference = line.reference_line();
        let mut t = DriftTracker::new(&line, 0.1);
        for (k, r) in reference.iter().enumerate() {
            t.push(k, Some(10.0 + 0.99 * (r - 10.0)));
        }
        t.end_line();
        let f = t.correction(Half::Forward);
        let b = t.correction(Half::Backward);
        // Forward: the error is +0.01·9u µm, ×0.5 (the first line's weight) / 0.1 µm/V
        // = 0.45·u V.
        assert!((f.slope_v - 0.45).abs() < 0.01, "{f:?}");
        assert!(f.offset_v.abs() < 0.01, "{f:?}");
        assert!((b.slope_v + 0.45).abs() < 0.01, "{b:?}");
    }

    /// Each line's mean of `errors` (whole lines of `line`), µm.
    fn line_means(errors: &[f64], line: &ScanLine) -> Vec<f64> {
        errors
            .chunks(line.samples())
            .map(|l| l.iter().sum::<f64>() / l.len() as f64)
            .collect()
    }

    /// The largest magnitude in `e`.
    fn worst(e: &[f64]) -> f64 {
        e.iter().fold(0.0_f64, |m, v| m.max(v.abs()))
    }

    /// Drives `lines` lines of `line` on a linear scanner `x = gain·(v + offset(t))`
    /// through `tracker` as the device does: each sample's drive is the line's table
    /// plus the live offset in force (written a sample at a time), and the table is
    /// rebuilt at each line's end. Returns each sample's position error, µm.
    fn drive(
        tracker: &mut DriftTracker,
        line: &ScanLine,
        lines: usize,
        gain: f64,
        offset_v: impl Fn(f64) -> f64,
    ) -> Vec<f64> {
        let reference = line.reference_line();
        let base: Vec<f64> = reference.iter().map(|r| r / 0.1).collect();
        // From the correction in force (none, on a new tracker).
        let mut table = base.clone();
        tracker.apply(&base, &mut table);
        let dt = 1.0 / line.sample_rate_hz();
        let mut errors = Vec::with_capacity(lines * reference.len());
        for l in 0..lines {
            for (k, r) in reference.iter().enumerate() {
                let t = (l * reference.len() + k) as f64 * dt;
                let x = gain * (table[k] + tracker.live_v() + offset_v(t));
                errors.push(x - r);
                tracker.push(k, Some(x));
            }
            tracker.end_line();
            tracker.apply(&base, &mut table);
        }
        errors
    }

    #[test]
    fn a_slow_line_follows_an_offset_step_at_the_live_time_constant() {
        // A 1 s line (live) on an exact scanner whose offset steps by 0.1 V (10 nm)
        // 0.3 s into the line: a first-order loop of time constant τ leaves the step
        // times e^(−t/τ) after t.
        let line = ScanLine::new(100_000.0, 1.0, 10.0, 18.0).unwrap();
        let mut tracker = DriftTracker::new(&line, 0.1);
        assert!(tracker.is_live());
        tracker.begin_image();
        let step_at = 0.3;
        let errors = drive(&mut tracker, &line, 1, 0.1, |t| {
            if t >= step_at { 0.1 } else { 0.0 }
        });
        let at = |t: f64| errors[((step_at + t) * 100_000.0).round() as usize];
        assert!(errors[..30_000].iter().all(|e| e.abs() < 1e-12));
        for n in [0.5_f64, 1.0, 2.0, 3.0] {
            let expected = 0.01 * (-n).exp();
            let got = at(n * LIVE_TIME_CONSTANT_S);
            assert!(
                (got - expected).abs() < 0.01 * 0.01,
                "after {n} τ: {got} µm, expected {expected}"
            );
        }
        // A line shorter than a second (0.5 s) follows at the short time constant.
        let short = ScanLine::new(100_000.0, 2.0, 10.0, 18.0).unwrap();
        assert_eq!(live_time_constant_s(&short), SHORT_LIVE_TIME_CONSTANT_S);
        let mut tracker = DriftTracker::new(&short, 0.1);
        assert!(tracker.is_live());
        tracker.begin_image();
        let errors = drive(&mut tracker, &short, 1, 0.1, |t| {
            if t >= 0.05 { 0.1 } else { 0.0 }
        });
        for n in [0.5_f64, 1.0, 1.5] {
            let expected = 0.01 * (-n).exp();
            let got =
                errors[((0.05 + n * SHORT_LIVE_TIME_CONSTANT_S) * 100_000.0).round() as usize];
            assert!(
                (got - expected).abs() < 0.01 * 0.01,
                "after {n} τ on a short line: {got} µm, expected {expected}"
            );
        }
        // A fast line (0.1 s) has no live correction: the step stays until the line
        // ends.
        let fast = ScanLine::new(100_000.0, 10.0, 10.0, 18.0).unwrap();
        let mut tracker = DriftTracker::new(&fast, 0.1);
        assert!(!tracker.is_live());
        let errors = drive(&mut tracker, &fast, 1, 0.1, |t| {
            if t >= 0.03 { 0.1 } else { 0.0 }
        });
        assert!((errors[9_999] - 0.01).abs() < 1e-12);
        assert_eq!(tracker.live_v(), 0.0);
    }

    #[test]
    fn on_slow_lines_the_correction_between_lines_still_learns_the_slope() {
        // A scanner 1 % less sensitive than the drive assumes: it needs a slope and an
        // offset per half, c = r·(1/0.099 − 10) V for the reference r = 14.1 ± 9u µm.
        // The live offset alone would chase the triangle within each line; the
        // correction between lines must learn it, and take it over from the live one,
        // at its time constant on live lines (4 s: a gain of a quarter a line).
        let line = ScanLine::new(100_000.0, 1.0, 14.1, 18.0).unwrap();
        let mut tracker = DriftTracker::new(&line, 0.1);
        tracker.begin_image();
        let lines = 80;
        let errors = drive(&mut tracker, &line, lines, 0.099, |_| 0.0);
        let k = 1.0 / 0.099 - 10.0;
        let f = tracker.total_correction(Half::Forward);
        let b = tracker.total_correction(Half::Backward);
        assert!((f.slope_v - 9.0 * k).abs() < 0.002 * 9.0 * k, "{f:?}");
        assert!((b.slope_v + 9.0 * k).abs() < 0.002 * 9.0 * k, "{b:?}");
        assert!((f.offset_v - 14.1 * k).abs() < 0.002 * 14.1 * k, "{f:?}");
        assert!(
            tracker.live_v().abs() < 0.01 * 14.1 * k,
            "live {} V",
            tracker.live_v()
        );
        // The last line follows to within a nanometre.
        let last = &errors[(lines - 1) * line.samples()..];
        let worst = last.iter().fold(0.0_f64, |m, e| m.max(e.abs()));
        assert!(worst < 1e-3, "worst {worst} µm");
    }

    #[test]
    fn a_lead_in_filter_that_knows_little_takes_the_least_squares_line() {
        // The oracle: the growing-memory least-squares fit of a line through n
        // equally good points corrects its offset by α = 2(2n − 1)/(n(n + 1)) and its
        // slope by β = 6/(n(n + 1)) of the n-th point's residual. A Kalman filter of
        // offset and rate whose priors are wide against the measurements' noise has
        // the same gains from the second point on (the first takes the offset whole).
        // 10 µm a line: nothing known; the measurements 10⁸ times better in variance
        // than the priors (not more: the covariance's update loses digits as 1 − α).
        let mut filter = LeadInFilter::new(10.0);
        let r = 1e-6; // µm²
        let (alpha, beta) = filter.update(r, 1.0);
        // (To the measurement's variance over the offset's prior, 10⁻⁴.)
        assert!(
            (alpha - 1.0).abs() < 2e-4 && beta.abs() < 1e-9,
            "{alpha} {beta}"
        );
        for n in 2..=6 {
            let nf = n as f64;
            let (alpha, beta) = filter.update(r, 1.0);
            let want = (
                2.0 * (2.0 * nf - 1.0) / (nf * (nf + 1.0)),
                6.0 / (nf * (nf + 1.0)),
            );
            assert!(
                (alpha - want.0).abs() < 1e-4 && (beta - want.1).abs() < 1e-4,
                "line {n}: ({alpha}, {beta}) against {want:?}"
            );
        }
        // Measurements a hundred times noisier than the rate's prior (σ 10 nm a line
        // against 1 nm): the rate stays near the prior's zero, where four lines of
        // least squares would take their scatter's slope (σ·√(12/60) = 4.5 nm a line)
        // nearly whole.
        let mut cautious = LeadInFilter::new(0.001);
        let total_beta: f64 = (0..4).map(|_| cautious.update(1e-4, 1.0).1).sum();
        assert!(total_beta < 0.05, "{total_beta}");
        // The rate's variance never grows beyond its prior without process noise,
        // and shrinks with every line; decaying it scales the variance by d².
        let mut f = LeadInFilter::new(0.001);
        let mut last = f.p[1][1];
        for _ in 0..4 {
            f.update(1e-6, 1.0);
            assert!(f.p[1][1] <= last, "{:?}", f.p);
            last = f.p[1][1];
        }
        let mut g = f;
        let mut h = f;
        g.update(1e-6, 1.0);
        h.update(1e-6, 0.5);
        assert!(
            (h.p[1][1] - 0.25 * g.p[1][1]).abs() < 1e-18,
            "{:?} {:?}",
            g.p,
            h.p
        );
    }

    #[test]
    fn a_lines_offset_noise_is_the_sensors_not_the_lines_shape() {
        // The oracle: n readings of a line whose error has a shape (a slope and a
        // bow of 50 nm, as a 1 µm line's residual has) plus the sensor's white noise
        // σ: the variance of their mean is σ²/n, whatever the shape. The shape's
        // scatter (1.4 times σ²/n more, taken about the mean) is left out.
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(17);
        let n = 20_000;
        let sigma = 0.1;
        let mut scatter = Scatter::default();
        let mut about_mean = (0.0, 0.0);
        for k in 0..n {
            let u = 2.0 * k as f64 / n as f64 - 1.0;
            let shape = 0.3 + 0.1 * u + 0.05 * (1.0 - 2.0 * u * u);
            let z: f64 = StandardNormal.sample(&mut rng);
            let e = shape + sigma * z;
            scatter.push(e);
            about_mean.0 += e;
            about_mean.1 += e * e;
        }
        let want = sigma * sigma / n as f64;
        let got = scatter.offset_variance();
        assert!((got / want - 1.0).abs() < 0.05, "{got} against {want}");
        let nf = n as f64;
        let naive = (about_mean.1 / nf - (about_mean.0 / nf).powi(2)) / nf;
        assert!(
            naive > 1.2 * want,
            "the shape's scatter: {naive} against {want}"
        );
        // Too few readings measure nothing.
        let mut two = Scatter::default();
        two.push(1.0);
        two.push(2.0);
        assert_eq!(two.offset_variance(), f64::INFINITY);
    }

    #[test]
    fn a_lead_in_that_learns_the_rate_follows_logarithmic_creep_into_the_image() {
        // The oracle: creep after a move, x = c·ln(1 + t/τ) (τ = 0.1 s), on an exact
        // scanner x = 0.1·(v + offset), 10 lines/s, its first line 1 s after the
        // move: 4.3 nm a line then, 1.9 nm a line 1.6 s later. A lead-in of 4 lines
        // that learns offset and rate, the rate then slowing as one over the time
        // since the move, starts the 16-line image on the creep; a running mean over
        // the same lead-in and a held rate leave the image lagging behind it.
        let line = ScanLine::new(100_000.0, 10.0, 1.0, 14.1).unwrap();
        let period = line.period_s();
        let (since, tau, c_v) = (1.0, 0.1, -0.5);
        let lead = 4;
        let creep = move |t0: f64| move |t: f64| c_v * (1.0 + (since + t0 + t) / tau).ln();
        let image_errors = |tracker: &mut DriftTracker| -> Vec<f64> {
            drive(tracker, &line, lead, 0.1, creep(0.0));
            tracker.begin_image();
            let errors = drive(tracker, &line, 16, 0.1, creep(lead as f64 * period));
            line_means(&errors, &line)
        };
        let mut plain = DriftTracker::new(&line, 0.1);
        let lagging = worst(&image_errors(&mut plain));
        let mut learning = DriftTracker::new(&line, 0.1).learning_rate_in_lead_in();
        learning.set_time_since_move(since);
        let following = worst(&image_errors(&mut learning));
        // The creep's own step over a line at the image's start: 4.3 nm·… (the
        // scale: c·0.1 µm/V·period/(t + τ)).
        let step_um = (0.1 * c_v * period / (since + lead as f64 * period + tau)).abs();
        assert!(
            lagging > 3.0 * step_um,
            "{lagging} µm, a line's creep {step_um} µm"
        );
        assert!(
            following < 0.3 * lagging && following < step_um,
            "{following} µm against {lagging} µm (a line's creep {step_um} µm)"
        );
        // Not told when the scanner moved (no decay; the rate's prior that of a line
        // period after the move, wider), the rate learned over the lead-in
        // overshoots the image's slower creep.
        let mut held = DriftTracker::new(&line, 0.1).learning_rate_in_lead_in();
        let overshooting = worst(&image_errors(&mut held));
        assert!(
            following < 0.5 * overshooting,
            "{following} µm with the decay, {overshooting} µm without"
        );
    }

    #[test]
    fn a_difference_between_the_halves_is_taken_out_as_offsets_and_makes_no_rate() {
        // The oracle: an exact scanner x = 0.1·(v + offset) at 10 lines/s whose
        // trace sits 0.1 V (10 nm) above its drive and whose retrace as much below
        // from the lead-in's second line on (a difference between the halves: the
        // loop's shape, settling after a step), read through a sensor of white noise
        // σ, under a common drift of `ramp_v` a line (drift moves the whole loop).
        // Without noise or drift, a lead-in that learns the rate takes the difference
        // out as the halves' offsets, learns no rate, and the image stays on the
        // reference (rates learned half by half take the change as the halves
        // drifting apart, and carry that into the image). With the sensor's noise (100 nm), each
        // half's offset is measured with its own noise, but the rate is learned
        // from their common offset: both halves carry the same rate into the image
        // (rates learned half by half differ by the noise, and move the halves
        // apart line by line), near the ramp's.
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let line = ScanLine::new(100_000.0, 10.0, 1.0, 14.1).unwrap();
        let reference = line.reference_line();
        let base: Vec<f64> = reference.iter().map(|r| r / 0.1).collect();
        // From the lead-in's second line on (its first takes a constant offset whole).
        let half_offset_v = |l: usize, k: usize| match (l, line.locate(k).0) {
            (0, _) => 0.0,
            (_, Half::Forward) => 0.1,
            (_, Half::Backward) => -0.1,
        };
        let run = |ramp_v: f64, sigma_um: f64| {
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(5);
            let mut tracker = DriftTracker::new(&line, 0.1).learning_rate_in_lead_in();
            tracker.set_time_since_move(10.0);
            let mut table = base.clone();
            let mut image_worst: f64 = 0.0;
            for l in 0..16 {
                if l == 4 {
                    tracker.begin_image();
                }
                for (k, r) in reference.iter().enumerate() {
                    let x = 0.1 * (table[k] + half_offset_v(l, k) + ramp_v * l as f64);
                    if l >= 8 {
                        image_worst = image_worst.max((x - r).abs());
                    }
                    let z: f64 = StandardNormal.sample(&mut rng);
                    tracker.push(k, Some(x + sigma_um * z));
                }
                tracker.end_line();
                tracker.apply(&base, &mut table);
            }
            (tracker.rate(), image_worst)
        };
        let ([f, b], worst_um) = run(0.0, 0.0);
        assert!(
            f.offset_v.abs() < 1e-9 && b.offset_v.abs() < 1e-9,
            "rates {f:?} {b:?}"
        );
        assert!(worst_um < 1e-6, "{worst_um} µm off the reference");
        let ([f, b], _) = run(-0.02, 0.1);
        assert!(
            (f.offset_v - b.offset_v).abs() < 1e-12,
            "the halves' rates {f:?} {b:?}"
        );
        // Near the ramp: 0.02 V a line, the rate slowing as creep's since the move
        // (10 s before: by 14 % over the 16 lines), against a line's offset
        // measured to 100 nm/√5000 (1.4 nm, 0.014 V).
        assert!(
            (f.offset_v - 0.02).abs() < 0.005,
            "the rate {} V a line, the ramp 0.02",
            f.offset_v
        );
        // A rate started from the last frame's (measured half by half over its
        // image) is one for both halves too: their mean; the slopes' stay per half.
        let mut started = DriftTracker::new(&line, 0.1);
        let half = |offset_v, slope_v| HalfCorrection { offset_v, slope_v };
        started.start_rate([half(0.01, 0.002), half(0.03, -0.001)]);
        assert_eq!(started.rate(), [half(0.02, 0.002), half(0.02, -0.001)]);
    }
}
