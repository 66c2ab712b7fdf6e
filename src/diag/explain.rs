//! Plain words for a finding: what it is, how big, where it shows, and what on a real
//! printer causes it.

use super::engine::MotionScale;
use super::Channel;
use crate::profile::{AxisModel, Effect};

/// The explanation of `effect` found on axis `axis`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sentence(
    effect: Effect,
    axis: &str,
    channel: Channel,
    contribution_rms: f64,
    noise_rms: f64,
    model: &AxisModel,
    scale: &MotionScale,
    shared: &str,
    windows: usize,
) -> String {
    let unit = match channel {
        Channel::Pos => "mm",
        Channel::Acc => "mm/s²",
    };
    let size = format!(
        "{contribution_rms:.3} {unit} RMS in the {} channel, {:.2}× the sensor noise",
        channel.name(),
        contribution_rms / noise_rms.max(1e-300)
    );
    let shows = if windows == 0 {
        "throughout the recording".to_string()
    } else {
        format!("mostly {shared}")
    };
    let k = model.stiffness_kg_s2;
    let m = model.mass_kg;
    match effect {
        Effect::CoulombFriction { force } => format!(
            "Coulomb friction of {force:.0} mN opposes every motion of {axis} ({:.1} % of the typical inertial force; a lag of up to {:.1} µm; {size}); it shows {shows}. \
             On a printer: rail or bearing preload, a dry or dirty linear guide, or belt and idler drag.",
            100.0 * force / scale.force_mn,
            1e3 * force / k
        ),
        Effect::QuadraticDrag { coefficient } => format!(
            "Drag growing with the square of {axis}'s speed, {coefficient:.3e} kg/mm ({:.0} mN at {:.0} mm/s; {size}); it shows {shows}. \
             On a printer: a cable chain, PTFE tube or fan duct rubbing, and air drag on a large tool head.",
            coefficient * scale.speed_mm_s * scale.speed_mm_s,
            scale.speed_mm_s
        ),
        Effect::CableStiffness { coefficient } => format!(
            "A spring force growing with the square of {axis}'s position, {coefficient:.3e} kg/(mm·s²) ({:.0} mN, a static offset of {:.1} µm, at {axis} = {:.0} mm; {size}); it shows {shows}. \
             On a printer: the cable bundle or drag chain pulling harder the further the carriage is from its anchor.",
            coefficient * scale.position_mm * scale.position_mm,
            1e3 * coefficient * scale.position_mm * scale.position_mm / k,
            scale.position_mm
        ),
        Effect::Backlash { width } => format!(
            "Play of {:.1} µm between the motor and {axis}'s carriage ({size}); it shows {shows}, where the drive crosses the gap before the carriage follows. \
             On a printer: a loose pulley grub screw, worn or skipping belt teeth, or a slack belt.",
            1e3 * width
        ),
        Effect::SecondMode {
            frequency_hz,
            damping_ratio,
            mass_ratio,
        } => format!(
            "A second resonance on {axis} at {frequency_hz:.1} Hz (damping ratio {damping_ratio:.3}, modal mass {:.1} % of the axis; {size}); it shows {shows}. \
             On a printer: the tool head, hot end or gantry flexing — a loose hot-end or sensor mount, a flexible frame or bed.",
            100.0 * mass_ratio
        ),
        Effect::StiffnessVariation { slope } => {
            let f0 = (k / m).sqrt() / std::f64::consts::TAU;
            format!(
                "{axis}'s drive stiffness changes by {:.2} % per 100 mm of travel (the resonance moves by {:.2} Hz per 100 mm from {f0:.1} Hz; {size}); it shows {shows}. \
                 On a printer: the belt's free length changing with position — a longer belt span is a softer spring.",
                100.0 * slope * 100.0,
                f0 * 0.5 * slope * 100.0
            )
        }
        Effect::TimeDelay { seconds } => format!(
            "{axis} responds {:.3} ms after its command ({size}); it shows {shows}. \
             On a printer: step-pulse queueing or driver filtering — or a sensor whose samples are time-stamped late.",
            1e3 * seconds
        ),
        Effect::AxisCoupling {
            source_axis,
            coefficient,
        } => {
            let src = ["x", "y"][source_axis.min(1)];
            format!(
                "{axis} feels {:.2} % of {src}'s inertial force ({size}); it shows {shows}. \
                 On a printer: a racked gantry or unequally tensioned CoreXY belts — or an accelerometer mounted about {:.1}° off the printer's axes.",
                100.0 * coefficient,
                coefficient.abs().asin().to_degrees()
            )
        }
    }
}
