//! Reading what `diagnose` compares: a CONTRACTS §4 recording (its own command columns), or
//! a Klipper raw accelerometer log with the G-code that was printed (the command from its
//! planned motion, the clock offset and the sensor's orientation found from the data as
//! `calibrate fit` does).

use std::io::BufRead;
use std::path::Path;

use super::{Channel, DiagData, DiagError, Recorded};
use crate::calib::data::{self, DataError, Format};
use crate::calib::run::{aligned_print_log, RunError};
use crate::io::recording::{RecordingError, RecordingReader};
use crate::profile::Profile;

/// Which channel to compare when a recording has both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Prefer {
    /// Acceleration when present (what a tool-head accelerometer measures; the channel in
    /// which every effect of the vocabulary, a second mode included, is identifiable),
    /// else position.
    #[default]
    Acceleration,
    /// Position when present (an encoder or camera), else acceleration.
    Position,
}

fn unusable(e: DataError) -> DiagError {
    DiagError::Run(RunError::Data(e))
}

/// The header line of a §4 recording (after `#` comments and blank lines), with its line
/// number.
fn header(path: &Path) -> Result<(u64, String), DiagError> {
    let f = std::fs::File::open(path).map_err(|source| {
        unusable(DataError::Recording(RecordingError::Io {
            file: path.display().to_string(),
            source,
        }))
    })?;
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|source| {
            unusable(DataError::Recording(RecordingError::Io {
                file: path.display().to_string(),
                source,
            }))
        })?;
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        return Ok((i as u64 + 1, t.to_string()));
    }
    Ok((0, String::new()))
}

/// Reads `path` for a diagnosis against `profile`.
pub fn load(
    path: &Path,
    profile: &Profile,
    gcode: Option<&[u8]>,
    prefer: Prefer,
) -> Result<DiagData, DiagError> {
    let file = path.display().to_string();
    match data::detect(path).map_err(unusable)? {
        Format::KlipperRaw => {
            let Some(gcode) = gcode else {
                return Err(DiagError::Unusable(format!(
                    "{file}: a Klipper accelerometer log has no command column: give the G-code that was printed with --gcode PRINTED.gcode (its planned motion is the command)"
                )));
            };
            let raw = data::read_klipper_raw(path).map_err(unusable)?;
            let (log, _) = aligned_print_log(&raw, profile, gcode, true)?;
            let [ax, ay] = log.acc_mm_s2;
            Ok(DiagData {
                file,
                ts_s: log.ts_s,
                t0_s: log.clock.t_start_s,
                cmd_mm: log.cmd_mm,
                has_cmd: [true, true],
                meas: [
                    Some(Recorded {
                        channel: Channel::Acc,
                        values: ax,
                    }),
                    Some(Recorded {
                        channel: Channel::Acc,
                        values: ay,
                    }),
                ],
                clock_from_data: true,
                command: format!(
                    "the printed G-code's planned motion on the log's clock (offset {:.4} s, found from the data; the sensor's orientation removed)",
                    log.clock.offset_s
                ),
            })
        }
        Format::Native => {
            let (line, h) = header(path)?;
            let names: Vec<String> = h.split(',').map(|c| c.trim().to_string()).collect();
            if !names.iter().any(|c| c == "cmd_x" || c == "cmd_y") {
                return Err(DiagError::Unusable(if gcode.is_some() {
                    format!(
                        "{file}:{line}: the recording has no command column (cmd_x, cmd_y): --gcode gives the command only for a Klipper raw accelerometer file (header #time,accel_x,accel_y,accel_z); add the commanded positions to the recording"
                    )
                } else {
                    format!(
                        "{file}:{line}: the recording has no command column (cmd_x, cmd_y) and no --gcode was given: record the commanded positions, or for a Klipper accelerometer log give the printed G-code with --gcode"
                    )
                }));
            }
            let mut r = RecordingReader::open(path).map_err(|e| unusable(e.into()))?;
            let c = r.channels;
            let mut t = Vec::new();
            let mut rows = Vec::new();
            while let Some(row) = r.next_row().map_err(|e| unusable(e.into()))? {
                t.push(row.t_s);
                rows.push(row);
            }
            if t.len() < 2 {
                return Err(DiagError::Unusable(format!(
                    "{file}: {} data rows: a diagnosis needs at least one second of data",
                    t.len()
                )));
            }
            let (t0, ts, n, _jitter) = data::clock(&t);
            let col = |f: &dyn Fn(&crate::io::recording::Row) -> f64| -> Vec<f64> {
                let v: Vec<f64> = rows.iter().map(f).collect();
                data::resample(&t, &v, t0, ts, n)
            };
            let cmd_mm = [
                if c.cmd[0] {
                    col(&|r| r.cmd[0])
                } else {
                    vec![0.0; n]
                },
                if c.cmd[1] {
                    col(&|r| r.cmd[1])
                } else {
                    vec![0.0; n]
                },
            ];
            let meas: [Option<Recorded>; 2] = std::array::from_fn(|a| {
                let pos = c.pos[a].then(|| Recorded {
                    channel: Channel::Pos,
                    values: col(&|r| r.pos[a]),
                });
                let acc = c.acc[a].then(|| Recorded {
                    channel: Channel::Acc,
                    values: col(&|r| r.acc[a]),
                });
                match prefer {
                    Prefer::Position => pos.or(acc),
                    Prefer::Acceleration => acc.or(pos),
                }
            });
            Ok(DiagData {
                file,
                ts_s: ts,
                t0_s: t0,
                cmd_mm,
                has_cmd: c.cmd,
                meas,
                clock_from_data: false,
                command: "the recording's cmd columns".into(),
            })
        }
    }
}
