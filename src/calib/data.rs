//! Calibration inputs on one uniform clock: CONTRACTS §4 recordings, and Klipper's raw
//! accelerometer files with the command rebuilt (Klipper's `TEST_RESONANCES` motion, or a
//! printed G-code file's planned motion), the clock offset and the sensor's orientation
//! found from the data.

// Loops run over several sample arrays at once; an index reads best there.
#![allow(clippy::needless_range_loop)]

use std::io::BufRead;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};

use super::fit::{AxisData, Channel};
use crate::io::recording::{RecordingError, RecordingReader};

/// Why calibration data cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The recording is malformed.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// The data cannot identify the axis; says what is missing.
    #[error("{0}")]
    Unusable(String),
}

/// The two kinds of input file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// CONTRACTS §4.
    Native,
    /// Klipper's `#time,accel_x,accel_y,accel_z`.
    KlipperRaw,
}

/// Which format a file is (by its first line).
pub fn detect(path: &Path) -> Result<Format, DataError> {
    let f = std::fs::File::open(path).map_err(|source| RecordingError::Io {
        file: path.display().to_string(),
        source,
    })?;
    let mut first = String::new();
    std::io::BufReader::new(f)
        .read_line(&mut first)
        .map_err(|source| RecordingError::Io {
            file: path.display().to_string(),
            source,
        })?;
    let h: String = first.chars().filter(|c| !c.is_whitespace()).collect();
    Ok(if h.starts_with("#time,accel_x,accel_y,accel_z") {
        Format::KlipperRaw
    } else {
        Format::Native
    })
}

/// Linear interpolation of `(t, v)` rows onto `t0 + k·ts`.
pub(crate) fn resample(t: &[f64], v: &[f64], t0: f64, ts: f64, n: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(n);
    let mut j = 0;
    for k in 0..n {
        let tk = t0 + k as f64 * ts;
        while j + 2 < t.len() && t[j + 1] < tk {
            j += 1;
        }
        let (ta, tb) = (t[j], t[j + 1]);
        let f = ((tk - ta) / (tb - ta)).clamp(0.0, 1.0);
        out.push(v[j] + (v[j + 1] - v[j]) * f);
    }
    out
}

/// The uniform clock of sample times `t`: (t0, ts, n, rms jitter in s).
pub(crate) fn clock(t: &[f64]) -> (f64, f64, usize, f64) {
    let n = t.len();
    let ts = (t[n - 1] - t[0]) / (n - 1) as f64;
    let jitter = (t
        .iter()
        .enumerate()
        .map(|(k, &tk)| (tk - t[0] - k as f64 * ts).powi(2))
        .sum::<f64>()
        / n as f64)
        .sqrt();
    (t[0], ts, n, jitter)
}

/// Facts about the clock of a recording.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct ClockInfo {
    /// Time of the first sample (s, the file's clock).
    pub t_start_s: f64,
    /// Mean sample rate (Hz).
    pub sample_rate_hz: f64,
    /// RMS deviation of the sample times from a uniform clock (s).
    pub jitter_rms_s: f64,
    /// Command clock relative to the recording's (s): the command's t = 0 is at this time
    /// of the recording (0 for §4 recordings, whose columns share a clock).
    pub offset_s: f64,
    /// Standard error of `offset_s` where the fit determined it (s; 0 otherwise).
    pub offset_se_s: f64,
}

fn check_clipping(name: &str, v: &[f64]) -> Result<(), DataError> {
    let max = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if max == 0.0 {
        return Ok(());
    }
    let at = v.iter().filter(|x| x.abs() >= max * (1.0 - 1e-9)).count();
    // Over 1 in 2000 samples at the largest magnitude: clipped, unless nearly every
    // sample is there (a constant channel: gravity on a quiet axis, noise below a count).
    let constant = at * 1000 > v.len() * 999;
    if at > 10 && at * 2000 > v.len() && !constant {
        return Err(DataError::Unusable(format!(
            "{name}: the sensor is clipped: {at} samples sit at ±{max:.0} mm/s², its full range; \
             lower the test acceleration (accel_per_hz) or raise the accelerometer's range"
        )));
    }
    Ok(())
}

/// Axes of a §4 recording, each with its command and its measured channel (acceleration
/// when both are present). `only` restricts to one axis.
pub fn native_axes(
    path: &Path,
    only: Option<usize>,
) -> Result<(Vec<(usize, AxisData)>, ClockInfo), DataError> {
    let mut r = RecordingReader::open(path)?;
    let c = r.channels;
    let mut t = Vec::new();
    let mut rows = Vec::new();
    while let Some(row) = r.next_row()? {
        t.push(row.t_s);
        rows.push(row);
    }
    let file = path.display();
    if t.len() < 200 {
        return Err(DataError::Unusable(format!(
            "{file}: {} samples: a calibration needs at least a second of data",
            t.len()
        )));
    }
    let (t0, ts, n, jitter) = clock(&t);
    let info = ClockInfo {
        t_start_s: t0,
        sample_rate_hz: 1.0 / ts,
        jitter_rms_s: jitter,
        offset_s: 0.0,
        offset_se_s: 0.0,
    };
    if (n as f64 - 1.0) * ts < 1.0 {
        return Err(DataError::Unusable(format!(
            "{file}: {:.2} s of data: a calibration needs at least a second",
            (n as f64 - 1.0) * ts
        )));
    }
    let mut out = Vec::new();
    let mut reasons = Vec::new();
    for a in 0..2 {
        if only.is_some_and(|o| o != a) {
            continue;
        }
        let name = ["x", "y"][a];
        if !c.cmd[a] || !(c.acc[a] || c.pos[a]) {
            reasons.push(format!(
                "axis {name}: needs cmd_{name} and acc_{name} (or pos_{name})"
            ));
            continue;
        }
        let cmd: Vec<f64> = rows.iter().map(|r| r.cmd[a]).collect();
        let lo = cmd.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = cmd.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        if hi - lo < 1e-3 {
            reasons.push(format!(
                "axis {name}: cmd_{name} does not move (range {:.4} mm): no motion to identify it from — a recording of the other axis?",
                hi - lo
            ));
            continue;
        }
        let (channel, meas): (Channel, Vec<f64>) = if c.acc[a] {
            (Channel::Acc, rows.iter().map(|r| r.acc[a]).collect())
        } else {
            (Channel::Pos, rows.iter().map(|r| r.pos[a]).collect())
        };
        if channel == Channel::Acc {
            check_clipping(&format!("{file}: acc_{name}"), &meas)?;
        }
        out.push((
            a,
            AxisData {
                ts_s: ts,
                t0_s: t0,
                cmd_mm: resample(&t, &cmd, t0, ts, n),
                meas: resample(&t, &meas, t0, ts, n),
                channel,
            },
        ));
    }
    if out.is_empty() {
        return Err(DataError::Unusable(format!(
            "{file}: nothing to identify: {}",
            reasons.join("; ")
        )));
    }
    Ok((out, info))
}

/// A Klipper raw accelerometer file.
#[derive(Debug, Clone)]
pub struct KlipperRaw {
    /// Host clock (s).
    pub t_s: Vec<f64>,
    /// Sensor axes, gravity included (mm/s²).
    pub acc: Vec<[f64; 3]>,
}

/// A decimal number as Klipper writes it (`%.6f`): an optional sign, digits, an optional
/// point and digits. With at most 15 digits the value is an integer mantissa over a power
/// of ten, both exact in f64, so one division rounds it correctly (Clinger's fast path);
/// anything else (exponents, longer numbers, `nan`) goes to the standard parser.
fn parse_number(b: &[u8]) -> Option<f64> {
    let slow = || {
        std::str::from_utf8(b)
            .ok()?
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
    };
    let (neg, digits) = match b.first() {
        Some(b'-') => (true, &b[1..]),
        Some(b'+') => (false, &b[1..]),
        _ => (false, b),
    };
    let (mut mantissa, mut count, mut frac, mut point) = (0u64, 0u32, 0usize, false);
    for &c in digits {
        match c {
            b'0'..=b'9' => {
                mantissa = mantissa * 10 + u64::from(c - b'0');
                count += 1;
                frac += usize::from(point);
            }
            b'.' if !point => point = true,
            _ => return slow(),
        }
        if count > 15 {
            return slow();
        }
    }
    if count == 0 {
        return None;
    }
    const POW10: [f64; 16] = [
        1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
    ];
    let v = mantissa as f64 / POW10[frac];
    Some(if neg { -v } else { v })
}

/// One chunk of a raw file parsed: its rows, and how many lines it had.
struct RawChunk {
    t_s: Vec<f64>,
    acc: Vec<[f64; 3]>,
    lines: u64,
    /// The first bad line: (line within the chunk, 1-based column, message).
    error: Option<(u64, u64, String)>,
    /// The first row whose time does not exceed the one before it in the chunk.
    not_increasing: Option<usize>,
}

/// One row exactly as Klipper writes it (four `%.6f`-style fields, commas, `\n` or
/// `\r\n`), read in one pass from `text[pos..]`: the row and where the next line starts.
/// `None` for anything else (comments, spaces, exponents, errors), which
/// [`parse_raw_chunk`] then reads line by line.
#[inline]
fn fast_row(text: &[u8], mut pos: usize) -> Option<([f64; 4], usize)> {
    const POW10: [f64; 16] = [
        1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
    ];
    let mut v = [0.0; 4];
    for (k, slot) in v.iter_mut().enumerate() {
        let neg = text.get(pos) == Some(&b'-');
        pos += usize::from(neg);
        let (mut mantissa, mut count, mut frac) = (0u64, 0u32, 0usize);
        while let Some(&c) = text.get(pos) {
            if !c.is_ascii_digit() {
                break;
            }
            mantissa = mantissa * 10 + u64::from(c - b'0');
            count += 1;
            pos += 1;
        }
        if text.get(pos) == Some(&b'.') {
            pos += 1;
            while let Some(&c) = text.get(pos) {
                if !c.is_ascii_digit() {
                    break;
                }
                mantissa = mantissa * 10 + u64::from(c - b'0');
                count += 1;
                frac += 1;
                pos += 1;
            }
        }
        if count == 0 || count > 15 {
            return None;
        }
        // Clinger's fast path, as in `parse_number`.
        let x = mantissa as f64 / POW10[frac];
        *slot = if neg { -x } else { x };
        let end = text.get(pos).copied();
        match (k, end) {
            (0..=2, Some(b',')) => pos += 1,
            (3, None) => {}
            (3, Some(b'\n')) => pos += 1,
            (3, Some(b'\r')) if text.get(pos + 1) == Some(&b'\n') => pos += 2,
            _ => return None,
        }
    }
    Some((v, pos))
}

fn parse_raw_chunk(text: &[u8]) -> RawChunk {
    let mut c = RawChunk {
        t_s: Vec::with_capacity(text.len() / 48),
        acc: Vec::with_capacity(text.len() / 48),
        lines: 0,
        error: None,
        not_increasing: None,
    };
    let mut pos = 0;
    while pos < text.len() {
        if let Some((v, next)) = fast_row(text, pos) {
            c.lines += 1;
            c.t_s.push(v[0]);
            c.acc.push([v[1], v[2], v[3]]);
            pos = next;
            continue;
        }
        let end = text[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map_or(text.len(), |i| pos + i);
        let line = &text[pos..end];
        pos = end + 1;
        c.lines += 1;
        let l = line.trim_ascii();
        if l.is_empty() || l[0] == b'#' {
            continue;
        }
        let mut v = [0.0; 4];
        let mut fields = l.split(|&b| b == b',');
        for (k, slot) in v.iter_mut().enumerate() {
            let column = k as u64 + 1;
            let Some(f) = fields.next() else {
                c.error = Some((
                    c.lines,
                    column,
                    "expected 4 fields: time,accel_x,accel_y,accel_z".into(),
                ));
                return c;
            };
            match parse_number(f.trim_ascii()) {
                Some(x) => *slot = x,
                None => {
                    c.error = Some((
                        c.lines,
                        column,
                        format!(
                            "not a number: {:?}",
                            String::from_utf8_lossy(f.trim_ascii())
                        ),
                    ));
                    return c;
                }
            }
        }
        c.t_s.push(v[0]);
        c.acc.push([v[1], v[2], v[3]]);
    }
    c.not_increasing = c.t_s.windows(2).position(|w| w[1] <= w[0]).map(|k| k + 1);
    c
}

/// A whole file, its megabyte blocks read in parallel (copying a large file out of the
/// page cache is a tenth of the whole fit's time on one core).
#[cfg(unix)]
fn read_parallel(path: &Path) -> std::io::Result<Vec<u8>> {
    use rayon::prelude::*;
    use std::os::unix::fs::FileExt;
    let f = std::fs::File::open(path)?;
    let len = usize::try_from(f.metadata()?.len()).map_err(std::io::Error::other)?;
    if len < 1 << 21 {
        return std::fs::read(path);
    }
    let mut buf = vec![0u8; len];
    buf.par_chunks_mut(1 << 20)
        .enumerate()
        .try_for_each(|(b, chunk)| f.read_exact_at(chunk, (b as u64) << 20))?;
    // A file that grew while being read: the standard way, which reads to its end.
    let mut probe = [0u8; 1];
    if f.read_at(&mut probe, len as u64)? != 0 {
        return std::fs::read(path);
    }
    Ok(buf)
}

#[cfg(not(unix))]
fn read_parallel(path: &Path) -> std::io::Result<Vec<u8>> {
    std::fs::read(path)
}

/// Reads a Klipper raw accelerometer file (`#time,accel_x,accel_y,accel_z`, `%.6f` rows),
/// in chunks parsed in parallel.
pub fn read_klipper_raw(path: &Path) -> Result<KlipperRaw, DataError> {
    use rayon::prelude::*;
    let file = path.display().to_string();
    let text = read_parallel(path).map_err(|source| RecordingError::Io {
        file: file.clone(),
        source,
    })?;
    // Chunks of about 1 MB, cut after a newline.
    let mut cuts = vec![0usize];
    while let Some(&last) = cuts.last() {
        let want = last + (1 << 20);
        if want >= text.len() {
            break;
        }
        match text[want..].iter().position(|&b| b == b'\n') {
            Some(i) => cuts.push(want + i + 1),
            None => break,
        }
    }
    cuts.push(text.len());
    let chunks: Vec<RawChunk> = cuts
        .par_windows(2)
        .map(|w| parse_raw_chunk(&text[w[0]..w[1]]))
        .collect();
    // Checked in order (errors name the first bad line), then copied in parallel.
    let (mut line_base, mut rows, mut prev_last) = (0u64, 0usize, None::<f64>);
    for c in &chunks {
        if let Some((line, column, message)) = &c.error {
            return Err(RecordingError::At {
                file,
                line: line_base + line,
                column: Some(*column),
                message: message.clone(),
            }
            .into());
        }
        // Rows are counted to give the line of a time that does not increase.
        let across = match (prev_last, c.t_s.first()) {
            (Some(p), Some(&t)) if t <= p => Some(0),
            _ => None,
        };
        if let Some(k) = across.or(c.not_increasing) {
            return Err(RecordingError::At {
                file,
                line: row_line(&text, rows + k),
                column: Some(1),
                message: format!("time {} does not increase", c.t_s[k]),
            }
            .into());
        }
        line_base += c.lines;
        rows += c.t_s.len();
        prev_last = c.t_s.last().copied().or(prev_last);
    }
    let mut t_s = vec![0.0; rows];
    let mut acc = vec![[0.0; 3]; rows];
    let mut parts = Vec::with_capacity(chunks.len());
    let (mut t_rest, mut a_rest) = (&mut t_s[..], &mut acc[..]);
    for c in &chunks {
        let (t, tr) = t_rest.split_at_mut(c.t_s.len());
        let (a, ar) = a_rest.split_at_mut(c.acc.len());
        (t_rest, a_rest) = (tr, ar);
        parts.push((t, a, c));
    }
    parts.into_par_iter().for_each(|(t, a, c)| {
        t.copy_from_slice(&c.t_s);
        a.copy_from_slice(&c.acc);
    });
    if t_s.len() < 200 || t_s[t_s.len() - 1] - t_s[0] < 1.0 {
        return Err(DataError::Unusable(format!(
            "{file}: {} samples over {:.2} s: a calibration needs at least a second of data",
            t_s.len(),
            t_s.last().map_or(0.0, |l| l - t_s[0])
        )));
    }
    Ok(KlipperRaw { t_s, acc })
}

/// The 1-based line of data row `row` (0-based): found by scanning once more, only on
/// the error path.
fn row_line(text: &[u8], row: usize) -> u64 {
    let mut seen = 0usize;
    for (i, line) in String::from_utf8_lossy(text)
        .split_terminator('\n')
        .enumerate()
    {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        if seen == row {
            return i as u64 + 1;
        }
        seen += 1;
    }
    0
}

/// The sensor's orientation found from the data.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Orientation {
    /// Gravity's direction in sensor axes (unit vector, pointing up as the sensor reads
    /// it at rest) and its magnitude (mm/s²).
    pub gravity_dir: [f64; 3],
    /// mm/s².
    pub gravity_mm_s2: f64,
    /// The printer axis that moved, in sensor axes (unit vector; its sign from the fit).
    pub axis_dir: [f64; 3],
    /// Share of the dynamic signal's variance along `axis_dir` (%).
    pub axis_variance_pct: f64,
}

/// The three sensor channels of a raw file resampled onto its uniform clock (linear
/// interpolation, as `resample`; blocks of samples in parallel, each finding its place in
/// the file's times once), checked for clipping.
fn uniform_channels(raw: &KlipperRaw) -> Result<([Vec<f64>; 3], ClockInfo), DataError> {
    use rayon::prelude::*;
    let (t0, ts, n, jitter) = clock(&raw.t_s);
    let (t, a) = (&raw.t_s, &raw.acc);
    const BLOCK: usize = 1 << 14;
    let mut ch = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
    {
        let [cx, cy, cz] = &mut ch;
        cx.par_chunks_mut(BLOCK)
            .zip(cy.par_chunks_mut(BLOCK))
            .zip(cz.par_chunks_mut(BLOCK))
            .enumerate()
            .for_each(|(b, ((ox, oy), oz))| {
                let k0 = b * BLOCK;
                let t_at = |k: usize| t0 + k as f64 * ts;
                // The sample before the block's first instant (the walk below moves on).
                let mut j = t
                    .partition_point(|&x| x < t_at(k0))
                    .saturating_sub(1)
                    .min(t.len() - 2);
                for i in 0..ox.len() {
                    let tk = t_at(k0 + i);
                    while j + 2 < t.len() && t[j + 1] < tk {
                        j += 1;
                    }
                    let f = ((tk - t[j]) / (t[j + 1] - t[j])).clamp(0.0, 1.0);
                    let (lo, hi) = (a[j], a[j + 1]);
                    ox[i] = lo[0] + (hi[0] - lo[0]) * f;
                    oy[i] = lo[1] + (hi[1] - lo[1]) * f;
                    oz[i] = lo[2] + (hi[2] - lo[2]) * f;
                }
            });
    }
    ch.par_iter()
        .enumerate()
        .map(|(k, c)| check_clipping(&format!("accel_{}", ["x", "y", "z"][k]), c))
        .collect::<Result<Vec<()>, DataError>>()?;
    Ok((
        ch,
        ClockInfo {
            t_start_s: t0,
            sample_rate_hz: 1.0 / ts,
            jitter_rms_s: jitter,
            offset_s: 0.0,
            offset_se_s: 0.0,
        },
    ))
}

/// Uniform resampling of a raw file and its projection on the direction that moved most
/// (the tested axis), perpendicular to gravity.
pub fn klipper_projection(
    raw: &KlipperRaw,
) -> Result<(Vec<f64>, ClockInfo, Orientation), DataError> {
    use rayon::prelude::*;
    let (ch, info) = uniform_channels(raw)?;
    let n = ch[0].len();
    let mean = Vector3::from_fn(|k, _| ch[k].iter().sum::<f64>() / n as f64);
    let g = mean.norm();
    let gdir = if g > 0.0 { mean / g } else { Vector3::z() };
    // The covariance, over fixed blocks in parallel.
    let t = crate::num::ordered_block_sums(n, 1 << 15, |range| {
        let mut s = [0.0f64; 6];
        for i in range {
            let (x, y, z) = (ch[0][i] - mean[0], ch[1][i] - mean[1], ch[2][i] - mean[2]);
            s[0] += x * x;
            s[1] += x * y;
            s[2] += x * z;
            s[3] += y * y;
            s[4] += y * z;
            s[5] += z * z;
        }
        s
    });
    let [sxx, sxy, sxz, syy, syz, szz] = t;
    let cov = Matrix3::new(sxx, sxy, sxz, sxy, syy, syz, sxz, syz, szz) / n as f64;
    let p = Matrix3::identity() - gdir * gdir.transpose();
    let eig = (p * cov * p).symmetric_eigen();
    let (imax, _) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    let dir: Vector3<f64> = eig.eigenvectors.column(imax).into();
    let total = cov.trace();
    if total <= 0.0 {
        return Err(DataError::Unusable(
            "the accelerometer saw no motion: a file with no motion cannot identify an axis".into(),
        ));
    }
    let along = (dir.transpose() * cov * dir)[0];
    let proj: Vec<f64> = (0..n)
        .into_par_iter()
        .map(|i| dir[0] * ch[0][i] + dir[1] * ch[1][i] + dir[2] * ch[2][i])
        .collect();
    Ok((
        proj,
        info,
        Orientation {
            gravity_dir: [gdir[0], gdir[1], gdir[2]],
            gravity_mm_s2: g,
            axis_dir: [dir[0], dir[1], dir[2]],
            axis_variance_pct: 100.0 * along / total,
        },
    ))
}

/// A Klipper accelerometer log of a print, in the printer's axes, with the commanded x/y
/// motion on its clock.
#[derive(Debug, Clone)]
pub struct PrintLog {
    /// Sample time (s) of the uniform clock.
    pub ts_s: f64,
    /// The clock, with the command's t = 0 on it (`offset_s`).
    pub clock: ClockInfo,
    /// Commanded x and y (mm) at the log's samples.
    pub cmd_mm: [Vec<f64>; 2],
    /// Measured x and y acceleration (mm/s², gravity and the sensor's rotation removed).
    pub acc_mm_s2: [Vec<f64>; 2],
    /// The sensor's orientation per printer axis (gravity, and that axis' direction).
    pub orientation: [Orientation; 2],
    /// Lag of the command on the log (samples from the log's first sample).
    pub lag_samples: f64,
}

impl PrintLog {
    /// Printer axis `a`'s command and measured acceleration.
    pub fn axis_data(&self, a: usize) -> AxisData {
        AxisData {
            ts_s: self.ts_s,
            t0_s: self.clock.t_start_s,
            cmd_mm: self.cmd_mm[a].clone(),
            meas: self.acc_mm_s2[a].clone(),
            channel: Channel::Acc,
        }
    }
}

/// Centred moving average over `width` samples (shorter at the ends).
fn moving_average(v: &[f64], width: usize) -> Vec<f64> {
    let n = v.len();
    let mut prefix = Vec::with_capacity(n + 1);
    prefix.push(0.0);
    for x in v {
        prefix.push(prefix[prefix.len() - 1] + x);
    }
    let half = width / 2;
    (0..n)
        .map(|i| {
            let (lo, hi) = (i.saturating_sub(half), (i + width - half).min(n));
            (prefix[hi] - prefix[lo]) / (hi - lo) as f64
        })
        .collect()
}

/// Reads a print's accelerometer log against its planned motion `planned` (x, y in mm at
/// the log's mean sample time, the plan's t = 0 at index 0): the clock offset from the
/// correlation of the commanded and measured horizontal acceleration magnitudes (which
/// do not depend on the sensor's orientation), then the sensor's rotation as the
/// orthonormal map (polar factor of the least-squares fit) from the commanded x/y
/// accelerations to the three sensor channels. Callers refine the offset (it includes
/// the axes' own delay).
pub fn print_log(raw: &KlipperRaw, planned: &[[f64; 2]]) -> Result<PrintLog, DataError> {
    let (ch, clock) = uniform_channels(raw)?;
    let n = ch[0].len();
    let ts = 1.0 / clock.sample_rate_hz;
    let mean = Vector3::from_fn(|k, _| ch[k].iter().sum::<f64>() / n as f64);
    let g = mean.norm();
    let gdir = if g > 0.0 { mean / g } else { Vector3::z() };
    let dyn_at = |i: usize| Vector3::new(ch[0][i], ch[1][i], ch[2][i]) - mean;
    let horizontal: Vec<f64> = (0..n)
        .map(|i| {
            let d = dyn_at(i);
            (d.norm_squared() - d.dot(&gdir).powi(2)).max(0.0).sqrt()
        })
        .collect();
    let second = |v: &[f64], i: usize| -> f64 {
        if i == 0 || i + 1 >= v.len() {
            0.0
        } else {
            (v[i + 1] - 2.0 * v[i] + v[i - 1]) / (ts * ts)
        }
    };
    let px: Vec<f64> = planned.iter().map(|p| p[0]).collect();
    let py: Vec<f64> = planned.iter().map(|p| p[1]).collect();
    let magnitude: Vec<f64> = (0..planned.len())
        .map(|i| second(&px, i).hypot(second(&py, i)))
        .collect();
    let no_motion = || {
        DataError::Unusable(
            "the printed G-code and the accelerometer log do not correlate: the log has no motion, or is of another print"
                .into(),
        )
    };
    let (lag, sign) = correlation_lag(&magnitude, &horizontal, ts).ok_or_else(no_motion)?;
    if sign < 0.0 {
        return Err(no_motion());
    }
    let cmd_mm = [shift(&px, lag, n), shift(&py, lag, n)];
    // The rotation is fitted below 10 Hz, where the axes follow their command (their
    // resonances would otherwise mix the axes' phases into the fit): both sides through
    // the same low-pass, two passes of a moving average 1/10 s wide.
    let width = ((0.1 / ts).round() as usize).max(1);
    let low = |v: Vec<f64>| moving_average(&moving_average(&v, width), width);
    let acc_cmd: [Vec<f64>; 2] =
        std::array::from_fn(|a| low((0..n).map(|i| second(&cmd_mm[a], i)).collect()));
    let sensor_low: [Vec<f64>; 3] =
        std::array::from_fn(|k| low((0..n).map(|i| ch[k][i] - mean[k]).collect()));
    // Sensor channel k ≈ M[k][0]·ẍ + M[k][1]·ÿ (normal equations, 2×2).
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    let mut sd = [[0.0f64; 2]; 3];
    for i in 0..n {
        let (x, y) = (acc_cmd[0][i], acc_cmd[1][i]);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
        for k in 0..3 {
            sd[k][0] += sensor_low[k][i] * x;
            sd[k][1] += sensor_low[k][i] * y;
        }
    }
    let det = sxx * syy - sxy * sxy;
    if det.is_nan() || det <= 1e-12 * (sxx * syy).max(f64::MIN_POSITIVE) {
        return Err(DataError::Unusable(
            "the printed G-code does not move both x and y independently: the sensor's orientation cannot be found from it".into(),
        ));
    }
    let m = nalgebra::Matrix3x2::from_fn(|k, j| {
        let (b0, b1) = (sd[k][0], sd[k][1]);
        if j == 0 {
            (b0 * syy - b1 * sxy) / det
        } else {
            (b1 * sxx - b0 * sxy) / det
        }
    });
    // The command must explain the slow motion the sensor saw, or this log is of
    // another print (or another part of the file).
    let (mut res, mut tot) = (0.0, 0.0);
    for i in 0..n {
        for k in 0..3 {
            let fit = m[(k, 0)] * acc_cmd[0][i] + m[(k, 1)] * acc_cmd[1][i];
            res += (sensor_low[k][i] - fit).powi(2);
            tot += sensor_low[k][i].powi(2);
        }
    }
    let explained_pct = 100.0 * (1.0 - res / tot.max(f64::MIN_POSITIVE));
    if explained_pct < 50.0 {
        return Err(DataError::Unusable(format!(
            "the printed G-code explains {explained_pct:.0} % of the motion the accelerometer saw (below 10 Hz): the log and the G-code do not correlate — a log of another print?"
        )));
    }
    let svd = m.svd(true, true);
    let rot = svd.u.expect("requested") * svd.v_t.expect("requested");
    let total: f64 = (0..n)
        .map(|i| dyn_at(i).norm_squared())
        .sum::<f64>()
        .max(f64::MIN_POSITIVE);
    let mut acc_mm_s2: [Vec<f64>; 2] = [Vec::with_capacity(n), Vec::with_capacity(n)];
    for i in 0..n {
        let d = dyn_at(i);
        for a in 0..2 {
            acc_mm_s2[a].push(d.dot(&rot.column(a)));
        }
    }
    let orientation = std::array::from_fn(|a| {
        let along: f64 = acc_mm_s2[a].iter().map(|x| x * x).sum();
        let dir = rot.column(a);
        Orientation {
            gravity_dir: [gdir[0], gdir[1], gdir[2]],
            gravity_mm_s2: g,
            axis_dir: [dir[0], dir[1], dir[2]],
            axis_variance_pct: 100.0 * along / total,
        }
    });
    let mut clock = clock;
    clock.offset_s = clock.t_start_s + lag * ts;
    Ok(PrintLog {
        ts_s: ts,
        clock,
        cmd_mm,
        acc_mm_s2,
        orientation,
        lag_samples: lag,
    })
}

/// Parameters of Klipper's `TEST_RESONANCES` motion (today's Klipper defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KlipperTest {
    /// `FREQ_START` (Hz).
    pub freq_start_hz: f64,
    /// `FREQ_END` (Hz).
    pub freq_end_hz: f64,
    /// `ACCEL_PER_HZ` (mm/s² per Hz).
    pub accel_per_hz: f64,
    /// `HZ_PER_SEC`.
    pub hz_per_s: f64,
    /// `SWEEPING_ACCEL` (mm/s²; the slow sweep superposed on the pulses).
    pub sweeping_accel_mm_s2: f64,
    /// `SWEEPING_PERIOD` (s; 0 = the plain pulse test of older Klipper).
    pub sweeping_period_s: f64,
    /// The printer's `max_accel`, used for the final stop (mm/s²).
    pub max_accel_mm_s2: f64,
}

impl Default for KlipperTest {
    fn default() -> KlipperTest {
        KlipperTest {
            freq_start_hz: 5.0,
            freq_end_hz: 135.0,
            accel_per_hz: 60.0,
            hz_per_s: 1.0,
            sweeping_accel_mm_s2: 400.0,
            sweeping_period_s: 1.2,
            max_accel_mm_s2: 5000.0,
        }
    }
}

/// Klipper's test motion as constant-acceleration pieces `(end time s, accel mm/s²)`:
/// its pulse generator (a square wave of acceleration, the frequency rising by `hz_per_s`)
/// with the sweeping variant's slow ±`sweeping_accel` square wave added, then the stop.
pub fn klipper_test_pieces(p: &KlipperTest) -> Vec<(f64, f64)> {
    let mut pulses = Vec::new();
    let (mut f, mut sign, mut time) = (p.freq_start_hz, 1.0, 0.0);
    while f <= p.freq_end_hz + 1e-6 {
        let t_seg = 0.25 / f;
        let a = p.accel_per_hz * f;
        time += t_seg;
        pulses.push((time, sign * a));
        time += t_seg;
        pulses.push((time, -sign * a));
        f += 2.0 * t_seg * p.hz_per_s;
        sign = -sign;
    }
    let mut out = Vec::new();
    let mut fraction = std::f64::consts::SQRT_2 * 0.125;
    let (mut t_rem, sweep) = if p.sweeping_period_s > 0.0 {
        (p.sweeping_period_s * fraction, p.sweeping_accel_mm_s2)
    } else {
        (f64::INFINITY, 0.0)
    };
    fraction += 0.25;
    let (mut last_t, mut sig) = (0.0, 1.0);
    for (next_t, a) in pulses {
        let mut t_seg = next_t - last_t;
        while t_rem <= t_seg {
            last_t += t_rem;
            out.push((last_t, a + sweep * sig));
            t_seg -= t_rem;
            t_rem = p.sweeping_period_s * fraction;
            fraction = 0.5;
            sig = -sig;
        }
        t_rem -= t_seg;
        out.push((next_t, a + sweep * sig));
        last_t = next_t;
    }
    // Klipper stops with the printer's max_accel, continuing in the direction of motion.
    let v: f64 = {
        let mut v = 0.0;
        let mut t = 0.0;
        for &(nt, a) in &out {
            v += a * (nt - t);
            t = nt;
        }
        v
    };
    if v.abs() > 1e-9 {
        let t_stop = v.abs() / p.max_accel_mm_s2;
        out.push((last_t + t_stop, -v.signum() * p.max_accel_mm_s2));
    }
    out
}

/// Samples a piecewise-constant acceleration program (starting at rest at 0 at t = 0):
/// positions (mm) at `t_first + k·ts`, k < n (rest before the start and after the end).
/// `pieces[j]` = (end time of piece j, its acceleration). The state at each piece's
/// start is accumulated once, in order; the samples are then independent and filled in
/// parallel blocks (the same values as one sequential walk).
pub fn sample_pieces(pieces: &[(f64, f64)], t_first: f64, ts: f64, n: usize) -> Vec<f64> {
    use rayon::prelude::*;
    // (t_j, x_j, v_j) at the start of piece j; the last entry is the end of the program.
    let mut starts = Vec::with_capacity(pieces.len() + 1);
    let (mut t_j, mut x_j, mut v_j) = (0.0f64, 0.0f64, 0.0f64);
    starts.push((t_j, x_j, v_j));
    for &(end, a) in pieces {
        let dt = end - t_j;
        x_j += v_j * dt + 0.5 * a * dt * dt;
        v_j += a * dt;
        t_j = end;
        starts.push((t_j, x_j, v_j));
    }
    const BLOCK: usize = 1 << 14;
    let mut out = vec![0.0; n];
    out.par_chunks_mut(BLOCK)
        .enumerate()
        .for_each(|(b, chunk)| {
            let k0 = b * BLOCK;
            let t_at = |k: usize| t_first + k as f64 * ts;
            // Pieces that end at or before the block's first instant are behind it.
            let mut j = pieces.partition_point(|p| p.0 <= t_at(k0));
            for (i, o) in chunk.iter_mut().enumerate() {
                let t = t_at(k0 + i);
                if t <= 0.0 {
                    *o = 0.0;
                    continue;
                }
                while j < pieces.len() && pieces[j].0 <= t {
                    j += 1;
                }
                let (t_s, x_s, v_s) = starts[j];
                let (a, v) = if j < pieces.len() {
                    (pieces[j].1, v_s)
                } else {
                    (0.0, 0.0)
                };
                let dt = t - t_s;
                *o = x_s + v * dt + 0.5 * a * dt * dt;
            }
        });
    out
}

/// Duration of a piece program (s).
pub fn pieces_duration_s(pieces: &[(f64, f64)]) -> f64 {
    pieces.last().map_or(0.0, |p| p.0)
}

/// `cmd` delayed by `lag_samples` (fractional) onto `n` samples, held at its ends.
pub fn shift(cmd: &[f64], lag_samples: f64, n: usize) -> Vec<f64> {
    let last = cmd[cmd.len() - 1];
    (0..n)
        .map(|k| {
            let x = k as f64 - lag_samples;
            if x <= 0.0 {
                cmd[0]
            } else if x >= (cmd.len() - 1) as f64 {
                last
            } else {
                let i = x.floor() as usize;
                let f = x - i as f64;
                cmd[i] + (cmd[i + 1] - cmd[i]) * f
            }
        })
        .collect()
}

/// Σ a·b over the shorter length, in four interleaved sums (one running sum waits on
/// each addition's latency; four keep the adder busy).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut s = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            s[k] += x[k] * y[k];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// Sums of consecutive blocks of `d` samples.
fn block_sums(v: &[f64], d: usize) -> Vec<f64> {
    v.chunks(d).map(|c| c.iter().sum()).collect()
}

/// The shift (samples, fractional) within ±`max_lag` by which `model` must be delayed to
/// match `meas` best, and the sign of the match: the largest |correlation| (an earlier
/// alignment can land half a period off with the sign flipped), refined by a parabola.
/// Searched first on sums of 4 samples, then sample by sample around the best.
pub fn best_lag(model: &[f64], meas: &[f64], max_lag: i64) -> Option<(f64, f64)> {
    let n = model.len().min(meas.len());
    let mm = meas[..n].iter().sum::<f64>() / n as f64;
    let centred: Vec<f64> = meas[..n].iter().map(|m| m - mm).collect();
    let corr_of = |model: &[f64], meas: &[f64], l: i64| -> f64 {
        let (a, b) = if l >= 0 {
            (0, l as usize)
        } else {
            ((-l) as usize, 0)
        };
        let len = model.len().min(meas.len()).saturating_sub(a.max(b));
        dot(&model[a..a + len], &meas[b..b + len])
    };
    let corr = |l: i64| corr_of(model, &centred, l);
    // The lag of the largest |correlation| (the earliest on ties), lags in parallel.
    let largest = |range: std::ops::RangeInclusive<i64>, c: &(dyn Fn(i64) -> f64 + Sync)| {
        use rayon::prelude::*;
        range.into_par_iter().map(|l| (l, c(l))).reduce(
            || (i64::MAX, 0.0f64),
            |a, b| {
                if b.1.abs() > a.1.abs() || (b.1.abs() == a.1.abs() && b.0 < a.0) {
                    b
                } else {
                    a
                }
            },
        )
    };
    const D: usize = 4;
    let centre = if max_lag > 8 * D as i64 {
        let (dm, dc) = (block_sums(&model[..n], D), block_sums(&centred, D));
        let m = max_lag / D as i64;
        largest(-m..=m, &|l| corr_of(&dm, &dc, l)).0 * D as i64
    } else {
        0
    };
    let w = if max_lag > 8 * D as i64 {
        2 * D as i64
    } else {
        max_lag
    };
    let best = largest(
        (centre - w).max(-max_lag)..=(centre + w).min(max_lag),
        &corr,
    );
    if !best.1.is_finite() || best.1 == 0.0 {
        return None;
    }
    let sign = best.1.signum();
    let (cm, c0, cp) = (
        sign * corr(best.0 - 1),
        sign * best.1,
        sign * corr(best.0 + 1),
    );
    let den = cm - 2.0 * c0 + cp;
    let frac = if den < 0.0 {
        (0.5 * (cm - cp) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some((best.0 as f64 + frac, sign))
}

/// Aligns a command (positions at the measurement's rate, starting at the command's own
/// t = 0) with a measured acceleration: the lag of the largest |cross-correlation| of the
/// commanded and measured accelerations, refined to a fraction of a sample. Returns the
/// command resampled on the measurement's samples and the lag (s; command t = 0 at
/// measurement time lag) and the correlation's sign.
pub fn align(cmd: &[f64], meas: &[f64], ts: f64) -> Option<(Vec<f64>, f64, f64)> {
    let acc_full: Vec<f64> = (0..cmd.len())
        .map(|i| {
            if i == 0 || i + 1 >= cmd.len() {
                0.0
            } else {
                cmd[i + 1] - 2.0 * cmd[i] + cmd[i - 1]
            }
        })
        .collect();
    let (lag_samples, sign) = correlation_lag(&acc_full, meas, ts)?;
    // The command at the measurement's sample times.
    let out = shift(cmd, lag_samples, meas.len());
    Some((out, lag_samples * ts, sign))
}

/// The lag (samples, fractional) at which `signal` (its own t = 0 at sample 0) matches
/// `meas` best — the largest |cross-correlation| of the two, means removed — and the
/// correlation's sign. Computed on sums of blocks of samples at about 400 Hz (the band
/// that moves an axis lies below 150 Hz): a few samples' precision, which callers refine.
pub fn correlation_lag(signal: &[f64], meas: &[f64], ts: f64) -> Option<(f64, f64)> {
    use rustfft::num_complex::Complex64;
    use rustfft::FftPlanner;
    let dec = ((1.0 / ts / 400.0).floor() as usize).max(1);
    let mean_s = signal.iter().sum::<f64>() / signal.len().max(1) as f64;
    let mean_m = meas.iter().sum::<f64>() / meas.len() as f64;
    let centred_sums = |v: &[f64], mean: f64| -> Vec<f64> {
        v.chunks(dec)
            .map(|c| c.iter().sum::<f64>() - mean * c.len() as f64)
            .collect()
    };
    let (acc, mdec) = (centred_sums(signal, mean_s), centred_sums(meas, mean_m));
    let n = mdec.len();
    let len = (n + acc.len()).next_power_of_two();
    // Both real sequences in one complex transform, z = meas + j·acc, separated per bin
    // (M[k] = (Z[k] + conj Z[−k]) / 2, A[k] = (Z[k] − conj Z[−k]) / 2j); the
    // cross-correlation is the inverse transform of M·conj(A).
    let mut z: Vec<Complex64> = (0..len)
        .map(|i| {
            Complex64::new(
                if i < n { mdec[i] } else { 0.0 },
                if i < acc.len() { acc[i] } else { 0.0 },
            )
        })
        .collect();
    let fft = FftPlanner::<f64>::new().plan_fft_forward(len);
    fft.process(&mut z);
    // The inverse by the same (already planned) forward transform: ifft(x) = conj(fft(conj
    // x)) / len; the scale does not move the peak, and only real parts are read.
    let mut a: Vec<Complex64> = (0..len)
        .map(|k| {
            let (zk, zc) = (z[k], z[(len - k) % len].conj());
            let m = (zk + zc) * 0.5;
            let s = (zk - zc) * Complex64::new(0.0, -0.5);
            (m * s.conj()).conj()
        })
        .collect();
    fft.process(&mut a);
    // corr[L] = Σ meas[i + L]·acc[i]: the command starts L blocks into the recording.
    let max_lag = n.saturating_sub(1);
    let min_lag = -(acc.len() as i64 - 1);
    let at = |l: i64| -> f64 {
        let idx = if l >= 0 {
            l as usize
        } else {
            (len as i64 + l) as usize
        };
        a[idx].re
    };
    let mut best = (0i64, 0.0f64);
    for l in min_lag..=max_lag as i64 {
        let c = at(l);
        if c.abs() > best.1.abs() {
            best = (l, c);
        }
    }
    if best.1 == 0.0 {
        return None;
    }
    let (l, c0) = best;
    let (cm, cp) = (at(l - 1), at(l + 1));
    let denom = cm - 2.0 * c0 + cp;
    let frac = if denom != 0.0 {
        (0.5 * (cm - cp) / denom).clamp(-0.5, 0.5)
    } else {
        0.0
    };
    Some(((l as f64 + frac) * dec as f64, c0.signum()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_decimal_parse_matches_the_standard_parser() {
        let mut x = 0.123_456_789f64;
        for k in 0..20_000 {
            x = (x * 7919.0 + 0.4071) % 20_000.0 - 10_000.0;
            for text in [format!("{x:.6}"), format!("{x:.3}"), format!("{}", k)] {
                let want: f64 = text.parse().unwrap();
                assert_eq!(parse_number(text.as_bytes()), Some(want), "{text}");
            }
        }
        for text in ["1e3", "-2.5E-2", "12345678901234567.5", "+4.25", "0.000001"] {
            assert_eq!(parse_number(text.as_bytes()), text.parse().ok(), "{text}");
        }
        for text in ["", "-", ".", "1.2.3", "abc", "nan", "inf", "1,5"] {
            assert_eq!(parse_number(text.as_bytes()), None, "{text}");
        }
    }

    #[test]
    fn one_pass_rows_read_as_the_line_by_line_parser_does() {
        // Klipper's rows, CRLF, a comment, a blank line, spaces, an exponent, a fifth
        // field: the fast path takes the plain rows, the rest falls back line by line.
        let text = "#time,accel_x,accel_y,accel_z\n\
            1.000000,-12.345678,0.5,9806.650000\r\n\
            \n\
            1.000312,+1.0,2.0,3.0\n\
            # a comment\n\
            1.000625, 4.0 ,5.0,6.0\n\
            1.000937,1e1,2.5E-1,-7\n\
            1.001250,1,2,3,4\n\
            1.001562,-0.000001,100,-200.125";
        let c = parse_raw_chunk(text.as_bytes());
        assert!(c.error.is_none(), "{:?}", c.error);
        assert_eq!(c.lines, 9);
        assert_eq!(
            c.t_s,
            [1.0, 1.000312, 1.000625, 1.000937, 1.00125, 1.001562]
        );
        assert_eq!(
            c.acc,
            [
                [-12.345678, 0.5, 9806.65],
                [1.0, 2.0, 3.0],
                [4.0, 5.0, 6.0],
                [10.0, 0.25, -7.0],
                [1.0, 2.0, 3.0],
                [-0.000001, 100.0, -200.125]
            ]
        );
        assert_eq!(c.not_increasing, None);
        let bad = parse_raw_chunk(b"1.0,1,2,3\n2.0,1,2,3\n1.5,1,2,3\n");
        assert_eq!(bad.not_increasing, Some(2));
        let err = parse_raw_chunk(b"1.0,1,2,3\n2.0,1,2\n");
        assert_eq!(err.error.map(|e| (e.0, e.1)), Some((2, 4)));
    }

    #[test]
    fn raw_file_errors_name_the_line_across_chunks() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("raw_data_x_t.csv");
        let mut text = String::from("#time,accel_x,accel_y,accel_z\n");
        // Over 2 MB: three chunks; the bad rows sit in the last one.
        let rows = 60_000;
        for k in 0..rows {
            text += &format!(
                "{:.6},{:.6},{:.6},{:.6}\n",
                10.0 + k as f64 / 3200.0,
                1.0,
                2.0,
                9800.0
            );
        }
        let bad_line = rows + 2;
        std::fs::write(&path, format!("{text}12.0,1.0,x,3.0\n")).unwrap();
        let e = read_klipper_raw(&path).unwrap_err().to_string();
        assert!(e.contains(&format!(":{bad_line}:3:")), "{e}");
        std::fs::write(&path, format!("{text}10.5,1.0,2.0,3.0\n")).unwrap();
        let e = read_klipper_raw(&path).unwrap_err().to_string();
        assert!(
            e.contains(&format!(":{bad_line}:1:")) && e.contains("does not increase"),
            "{e}"
        );
        std::fs::write(&path, &text).unwrap();
        assert_eq!(read_klipper_raw(&path).unwrap().t_s.len(), rows);
    }
}
