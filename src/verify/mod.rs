//! Firmware move checks: would a printer run this file as written?
//!
//! Reads any G-code file through [`crate::gcode`] and [`crate::plan`]'s interpreter (the
//! same way the firmware interprets it, never through the shaper's internals) and checks
//! every move against the rules Klipper and Marlin apply, with the nozzle, filament,
//! travel range and limits of the profile and the limits the file itself sets:
//!
//! | rule | firmware | what happens |
//! |---|---|---|
//! | `extrusion_cross_section` | Klipper `extruder.check_move` | a move with positive extrusion asking more than `max_extrude_cross_section` of filament per mm of path is refused ("Move exceeds maximum extrusion"), unless its E is at most nozzle × that ratio |
//! | `extrude_only_distance` | Klipper | an extruder-only move or retraction longer than `max_extrude_only_distance` is refused |
//! | `extrude_only_velocity` | Klipper | an extruder-only move or retraction faster than `max_extrude_only_velocity` is slowed (stretched) |
//! | `out_of_range` | Klipper (refuses: "Move out of range"), Marlin (software endstops clamp the move) | an end point outside `position_min_mm`/`position_max_mm` |
//! | `axis_feedrate` | Marlin `M203` per axis, Klipper `max_velocity` and `max_z_velocity` | a move faster than the limit in force is slowed as a whole |
//! | `extruder_velocity` | Marlin `M203 E` and the profile's extruder limit | a line whose feed makes the extruder faster than the profile allows |
//! | `arc_form` | Klipper `gcode_arcs` | `G2`/`G3` with `R`, or in relative mode, is refused |
//!
//! Refused lines stop a print (Klipper aborts it); stretched lines run, but slower than
//! written, so the timing a shaped file relies on is gone. Both fail a shaped file.
//!
//! ```
//! use hfbf_gcode::{profile::Profile, verify};
//! let p = Profile::default_profile();
//! // 6.5 mm of filament over 0.1 mm of path: far over the cross-section.
//! let r = verify::verify_reader(&b"G1 X0.1 E6.5 F60\n"[..], &p, |_| true).unwrap();
//! assert_eq!(r.refused, 1);
//! assert_eq!(r.violations[0].rule, verify::Rule::ExtrusionCrossSection);
//! ```

use std::collections::BTreeMap;
use std::io::BufRead;

use serde::Serialize;

use crate::gcode::{lex_line, LineReader, Statement};
use crate::plan::{syntax_error, Block, FirmwareLimits, Interpreter, Move, MoveKind, PlanError};
use crate::profile::{Flavor, Profile, AXIS_NAMES, RANGE_SLACK_MM};

/// Relative slack on speed limits: a feedrate rounded in the file may exceed a limit by
/// this fraction without being slowed noticeably.
const SPEED_SLACK: f64 = 1e-6;
/// Moves shorter than this in x/y/z are extruder-only (mm; Klipper's threshold).
const MIN_MOVE_MM: f64 = 1e-9;
/// Violations kept in a report (all are counted).
pub const MAX_KEPT: usize = 100;

/// A firmware rule.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// Klipper's maximum extrusion cross-section.
    ExtrusionCrossSection,
    /// Klipper's longest extruder-only move.
    ExtrudeOnlyDistance,
    /// Klipper's extruder-only speed limit.
    ExtrudeOnlyVelocity,
    /// Outside the travel range.
    OutOfRange,
    /// Faster than an axis (or the path) may go.
    AxisFeedrate,
    /// The extruder faster than its limit.
    ExtruderVelocity,
    /// An arc form Klipper refuses.
    ArcForm,
}

impl Rule {
    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Rule::ExtrusionCrossSection => "extrusion_cross_section",
            Rule::ExtrudeOnlyDistance => "extrude_only_distance",
            Rule::ExtrudeOnlyVelocity => "extrude_only_velocity",
            Rule::OutOfRange => "out_of_range",
            Rule::AxisFeedrate => "axis_feedrate",
            Rule::ExtruderVelocity => "extruder_velocity",
            Rule::ArcForm => "arc_form",
        }
    }
}

/// What the firmware does with the line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// It refuses the move (Klipper stops the print) or changes where it goes.
    Refused,
    /// It runs the move slower than written.
    Stretched,
}

/// One line that breaks a rule.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Violation {
    /// 1-based line.
    pub line: u64,
    /// 1-based column of the offending word (or the command).
    pub column: u32,
    /// The rule.
    pub rule: Rule,
    /// Refused or stretched.
    pub severity: Severity,
    /// What is wrong, with the numbers.
    pub message: String,
    /// The line's text.
    pub text: String,
}

/// Count and first line of one rule's violations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct RuleCount {
    /// Lines.
    pub count: u64,
    /// First line.
    pub first_line: u64,
}

/// The outcome of checking a file.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct VerifyReport {
    /// Lines read.
    pub lines: u64,
    /// Moves checked.
    pub moves: u64,
    /// Violations counted as failures: refused and stretched lines.
    pub refused: u64,
    /// See `refused`.
    pub stretched: u64,
    /// Violations the caller tolerated (e.g. lines copied unchanged from an input that
    /// already has them).
    pub tolerated: u64,
    /// Counted violations by rule.
    pub by_rule: BTreeMap<&'static str, RuleCount>,
    /// The first counted violations, in file order (at most [`MAX_KEPT`]).
    pub violations: Vec<Violation>,
}

impl VerifyReport {
    /// Whether no counted violation was found.
    pub fn passed(&self) -> bool {
        self.refused == 0 && self.stretched == 0
    }
}

/// The checks of one profile, fed line by line.
pub struct Verifier {
    interp: Interpreter,
    limits: FirmwareLimits,
    flavor: Flavor,
    nozzle_mm: f64,
    max_extrude_ratio: f64,
    filament_area_mm2: f64,
    max_e_only_distance_mm: f64,
    max_e_only_velocity_mm_s: f64,
    e_velocity_mm_s: f64,
    z_velocity_mm_s: f64,
    range: [(f64, f64); 3],
    blocks: Vec<Block>,
    found: Vec<(Rule, Severity, u32, String)>,
}

impl Verifier {
    /// Checks with the profile's extruder, travel range and limits.
    pub fn new(profile: &Profile) -> Verifier {
        let mut interp = Interpreter::new(profile);
        interp.set_range_check(false);
        // Arcs as the firmware cuts them: its chords are the moves it checks.
        interp.firmware_arcs(profile.firmware.arc_resolution_mm);
        let ex = &profile.extruder;
        let ax = profile.axes.limits();
        Verifier {
            interp,
            limits: FirmwareLimits::from_profile(profile),
            flavor: profile.firmware.flavor,
            nozzle_mm: ex.nozzle_diameter_mm,
            max_extrude_ratio: ex.max_extrude_ratio(),
            filament_area_mm2: ex.filament_area_mm2(),
            max_e_only_distance_mm: ex.max_extrude_only_distance_mm,
            max_e_only_velocity_mm_s: ex.max_extrude_only_velocity_mm_s,
            e_velocity_mm_s: profile.axes.e.velocity_mm_s,
            z_velocity_mm_s: profile.axes.z.velocity_mm_s,
            range: std::array::from_fn(|i| (ax[i].position_min_mm, ax[i].position_max_mm)),
            blocks: Vec::new(),
            found: Vec::new(),
        }
    }

    /// Checks one lexed line; returns the violations found on it (empty when it is fine).
    pub fn line(
        &mut self,
        line_no: u64,
        bytes: &[u8],
        st: &Statement,
    ) -> Result<Vec<Violation>, PlanError> {
        self.found.clear();
        self.check_arc(bytes, st);
        let mut blocks = std::mem::take(&mut self.blocks);
        blocks.clear();
        self.interp.interpret(line_no, bytes, st, &mut |b| {
            blocks.push(b);
            Ok(())
        })?;
        for b in &blocks {
            match b {
                Block::Limits(l) => self.limits = *l,
                Block::Move(mv) if mv.kind != MoveKind::Homing => self.check_move(mv, st),
                _ => {}
            }
        }
        self.blocks = blocks;
        let text = String::from_utf8_lossy(bytes).into_owned();
        Ok(self
            .found
            .drain(..)
            .map(|(rule, severity, column, message)| Violation {
                line: line_no,
                column,
                rule,
                severity,
                message,
                text: text.clone(),
            })
            .collect())
    }

    fn push(&mut self, rule: Rule, severity: Severity, column: u32, message: String) {
        // One violation per rule per line (an arc's chords repeat it).
        if !self.found.iter().any(|f| f.0 == rule) {
            self.found.push((rule, severity, column, message));
        }
    }

    fn check_arc(&mut self, bytes: &[u8], st: &Statement) {
        let Some((b'G', 2 | 3, None)) = st.code() else {
            return;
        };
        let column = st.command.map_or(1, |c| c.span().column());
        if st.has(b'R') {
            let c = st.word(b'R').map_or(column, |w| w.span.column());
            self.push(
                Rule::ArcForm,
                Severity::Refused,
                c,
                "Klipper refuses R-form arcs (\"G2/G3 does not support R moves\"); use I/J".into(),
            );
        } else if !self.interp.frame().absolute_xyz {
            self.push(
                Rule::ArcForm,
                Severity::Refused,
                column,
                "Klipper refuses arcs in relative mode (G91)".into(),
            );
        }
        let _ = bytes;
    }

    fn check_move(&mut self, mv: &Move, st: &Statement) {
        let col = |letter: u8| {
            st.word(letter)
                .map(|w| w.span.column())
                .unwrap_or_else(|| st.command.map_or(1, |c| c.span().column()))
        };
        let d = mv.delta();
        let xyz = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let feed = mv.feed_mm_s;
        let slack = 1.0 + SPEED_SLACK;
        if xyz < MIN_MOVE_MM {
            // Extruder only.
            if d[3] == 0.0 {
                return;
            }
            self.extrude_only(d[3], feed, col(b'E'), col(b'F'));
            return;
        }
        // Travel range of every end point.
        for i in 0..3 {
            let (lo, hi) = self.range[i];
            let v = mv.end[i];
            if v < lo - RANGE_SLACK_MM || v > hi + RANGE_SLACK_MM {
                let (side, bound) = if v < lo {
                    ("below position_min_mm", lo)
                } else {
                    ("above position_max_mm", hi)
                };
                self.push(
                    Rule::OutOfRange,
                    Severity::Refused,
                    col([b'X', b'Y', b'Z'][i]),
                    format!(
                        "move out of range: {} = {v:.4} mm is {side} {bound} (Klipper refuses it, Marlin's software endstops clamp it)",
                        AXIS_NAMES[i]
                    ),
                );
                break;
            }
        }
        if d[3] != 0.0 {
            let r = d[3] / xyz;
            if (d[0] == 0.0 && d[1] == 0.0) || r < 0.0 {
                // Klipper treats a retraction while moving like an extruder-only move.
                self.extrude_only(d[3], feed * r.abs(), col(b'E'), col(b'F'));
            } else if r > self.max_extrude_ratio && d[3] > self.nozzle_mm * self.max_extrude_ratio {
                self.push(
                    Rule::ExtrusionCrossSection,
                    Severity::Refused,
                    col(b'E'),
                    format!(
                        "move exceeds maximum extrusion ({:.3} mm² vs {:.3} mm²): {:.5} mm of filament over {:.5} mm of path",
                        r * self.filament_area_mm2,
                        self.max_extrude_ratio * self.filament_area_mm2,
                        d[3],
                        xyz
                    ),
                );
            }
            let e_speed = feed * r.abs();
            let e_limit = match self.flavor {
                Flavor::Klipper => self.e_velocity_mm_s,
                Flavor::Marlin | Flavor::RepRap => {
                    self.e_velocity_mm_s.min(self.limits.axis_velocity_mm_s[3])
                }
            };
            if e_speed > e_limit * slack {
                self.push(
                    Rule::ExtruderVelocity,
                    Severity::Stretched,
                    col(b'F'),
                    format!(
                        "the extruder would run at {e_speed:.2} mm/s, over its limit of {e_limit:.2} mm/s"
                    ),
                );
            }
        }
        match self.flavor {
            Flavor::Klipper => {
                let v = self.limits.velocity_mm_s;
                if feed > v * slack {
                    self.push(
                        Rule::AxisFeedrate,
                        Severity::Stretched,
                        col(b'F'),
                        format!(
                            "feed {feed:.2} mm/s is over the velocity limit in force ({v:.2} mm/s)"
                        ),
                    );
                }
                let vz = feed * d[2].abs() / xyz;
                if vz > self.z_velocity_mm_s * slack {
                    self.push(
                        Rule::AxisFeedrate,
                        Severity::Stretched,
                        col(b'F'),
                        format!(
                            "z would run at {vz:.2} mm/s, over max_z_velocity {:.2} mm/s",
                            self.z_velocity_mm_s
                        ),
                    );
                }
            }
            Flavor::Marlin | Flavor::RepRap => {
                for i in 0..3 {
                    let vi = feed * d[i].abs() / xyz;
                    let lim = self.limits.axis_velocity_mm_s[i];
                    if vi > lim * slack {
                        self.push(
                            Rule::AxisFeedrate,
                            Severity::Stretched,
                            col(b'F'),
                            format!(
                                "{} would run at {vi:.2} mm/s, over its maximum feedrate {lim:.2} mm/s (M203)",
                                AXIS_NAMES[i]
                            ),
                        );
                        break;
                    }
                }
            }
        }
    }

    fn extrude_only(&mut self, de: f64, e_speed: f64, e_col: u32, f_col: u32) {
        if de.abs() > self.max_e_only_distance_mm {
            self.push(
                Rule::ExtrudeOnlyDistance,
                Severity::Refused,
                e_col,
                format!(
                    "extrude only move too long ({:.3} mm vs {:.3} mm, max_extrude_only_distance)",
                    de.abs(),
                    self.max_e_only_distance_mm
                ),
            );
        }
        let mut lim = self.max_e_only_velocity_mm_s;
        if self.flavor != Flavor::Klipper {
            lim = lim.min(self.limits.axis_velocity_mm_s[3]);
        }
        if e_speed > lim * (1.0 + SPEED_SLACK) {
            self.push(
                Rule::ExtrudeOnlyVelocity,
                Severity::Stretched,
                f_col,
                format!("extruder-only speed {e_speed:.2} mm/s is over its limit of {lim:.2} mm/s"),
            );
        }
    }
}

/// Checks a whole file. `counts` decides, for each violation, whether it counts as a
/// failure (`true`) or is tolerated; syntax errors are errors.
pub fn verify_reader<R: BufRead>(
    input: R,
    profile: &Profile,
    mut counts: impl FnMut(&Violation) -> bool,
) -> Result<VerifyReport, PlanError> {
    let mut v = Verifier::new(profile);
    let mut reader = LineReader::new(input);
    let mut st = Statement::default();
    let mut report = VerifyReport::default();
    while let Some((line_no, bytes, _)) = reader.next_line()? {
        lex_line(bytes, &mut st).map_err(|e| syntax_error(line_no, bytes, &e))?;
        let before = v.interp.stats().segments;
        for viol in v.line(line_no, bytes, &st)? {
            if !counts(&viol) {
                report.tolerated += 1;
                continue;
            }
            match viol.severity {
                Severity::Refused => report.refused += 1,
                Severity::Stretched => report.stretched += 1,
            }
            let e = report.by_rule.entry(viol.rule.name()).or_default();
            if e.count == 0 {
                e.first_line = line_no;
            }
            e.count += 1;
            if report.violations.len() < MAX_KEPT {
                report.violations.push(viol);
            }
        }
        report.moves += v.interp.stats().segments - before;
        report.lines = line_no;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn profile(edit: impl FnOnce(&mut serde_json::Value)) -> Profile {
        let mut v: serde_json::Value =
            serde_json::from_str(crate::profile::DEFAULT_PROFILE_JSON).unwrap();
        edit(&mut v);
        Profile::from_json_str(&v.to_string(), std::path::Path::new("p.json")).unwrap()
    }

    fn check(p: &Profile, gcode: &str) -> VerifyReport {
        verify_reader(gcode.as_bytes(), p, |_| true).unwrap()
    }

    #[test]
    fn klippers_cross_section_rule_and_its_tiny_extrusion_exemption() {
        let p = Profile::default_profile();
        // 0.4 mm nozzle, 1.75 mm filament: at most 0.266 mm of E per mm of path…
        let r = check(&p, "G1 X10 E2.5 F600\n");
        assert!(r.passed(), "{r:?}");
        let r = check(&p, "G1 X10 E2.7 F600\n");
        assert_eq!(r.by_rule["extrusion_cross_section"].count, 1);
        assert_eq!(r.violations[0].column, 8);
        // …unless the E itself is at most nozzle × ratio = 0.106 mm.
        let r = check(&p, "G1 X0.001 E0.1 F0.6\n");
        assert!(r.passed(), "{r:?}");
        // Retractions while moving are not checked for cross-section.
        let r = check(&p, "G1 X0.1 E-0.5 F600\n");
        assert!(r.passed(), "{r:?}");
    }

    #[test]
    fn extrude_only_distance_and_speed() {
        let p = Profile::default_profile();
        let r = check(&p, "M83\nG1 E49 F600\nG1 E-49 F600\n");
        assert!(r.passed(), "{r:?}");
        let r = check(&p, "G1 E51 F600\n");
        assert_eq!(r.refused, 1);
        assert_eq!(r.violations[0].rule, Rule::ExtrudeOnlyDistance);
        // The default profile's extruder limit is 80 mm/s.
        let r = check(&p, "G1 E-1 F4800\n");
        assert!(r.passed(), "{r:?}");
        let r = check(&p, "G1 E-1 F6000\n");
        assert_eq!(r.stretched, 1);
        assert_eq!(r.violations[0].rule, Rule::ExtrudeOnlyVelocity);
        assert_eq!(r.violations[0].column, 8);
    }

    #[test]
    fn travel_range_names_the_axis_and_the_bound() {
        let p = profile(|v| {
            v["axes"]["x"]["limits"]["position_min_mm"] = 0.0.into();
            v["axes"]["x"]["limits"]["position_max_mm"] = 200.0.into();
        });
        let r = check(&p, "G1 X100 F600\nG1 X200.5 Y3\n");
        assert_eq!(r.refused, 1);
        let v = &r.violations[0];
        assert_eq!((v.line, v.column, v.rule), (2, 4, Rule::OutOfRange));
        assert!(
            v.message
                .contains("x = 200.5000 mm is above position_max_mm 200"),
            "{}",
            v.message
        );
    }

    #[test]
    fn marlin_axis_feedrates_come_from_m203() {
        let p = Profile::default_profile(); // Marlin, 250 mm/s per axis
        let r = check(&p, "G1 X10 F15000\n");
        assert!(r.passed(), "{r:?}");
        let r = check(&p, "G1 X20 F18000\n");
        assert_eq!(r.by_rule["axis_feedrate"].count, 1);
        // The file may raise it, as Marlin allows.
        let r = check(&p, "M203 X400\nG1 X20 F18000\n");
        assert!(r.passed(), "{r:?}");
        // A diagonal at 300 mm/s runs each axis at 212 mm/s.
        let r = check(&p, "G1 X10 Y10 F18000\n");
        assert!(r.passed(), "{r:?}");
    }

    #[test]
    fn klipper_refuses_r_arcs() {
        let p = profile(|v| v["firmware"]["flavor"] = "klipper".into());
        let r = check(&p, "G2 X10 Y0 R5 F600\n");
        assert_eq!(r.by_rule["arc_form"].count, 1);
        let r = check(&p, "G2 X10 Y0 I5 J0 F600\n");
        assert!(r.passed(), "{r:?}");
    }

    #[test]
    fn the_caller_can_tolerate_violations() {
        let p = Profile::default_profile();
        let r = verify_reader(&b"G1 E51 F600\n"[..], &p, |_| false).unwrap();
        assert!(r.passed());
        assert_eq!(r.tolerated, 1);
    }
}
