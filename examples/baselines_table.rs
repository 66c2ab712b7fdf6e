//! The README's controller comparison on the paper's two cases (virtual printer with the
//! paper's plant): `cargo run --release --example baselines_table`.

use hfbf_gcode::control::paper::{reference, CaseOptions, PaperCase};
use hfbf_gcode::control::track::{run_axis, Controller};
use hfbf_gcode::model::SimOptions;
use hfbf_gcode::profile::Profile;

fn main() {
    let p = Profile::paper_profile();
    let cases = [PaperCase::Staircase, PaperCase::Spiral];
    let refs: Vec<Vec<f64>> = cases
        .iter()
        .map(|&c| reference(c, CaseOptions::default()))
        .collect();
    println!("| controller | staircase RMS (µm) | staircase max (µm) | spiral RMS (µm) | spiral max (µm) |");
    println!("|---|---|---|---|---|");
    for name in Controller::names() {
        let c = Controller::from_name(name).unwrap();
        let mut row = format!("| `{name}` |");
        for r in &refs {
            let run = run_axis(
                r,
                &p.axes.x.model,
                &p.axes.x,
                p.sample_time_s,
                c,
                SimOptions::default(),
            )
            .unwrap();
            let (rms, max) = run.error_um(r);
            row += &format!(" {rms:.2} | {max:.1} |");
        }
        println!("{row}");
    }
}
