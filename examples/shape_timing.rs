//! Where does a shaped file lose time on the firmware? `cargo run --release --example
//! shape_timing -- FILE.gcode [controller] [PROFILE.json]`: shapes in memory, re-plans the
//! result with the firmware's own motion law (Klipper's with its batch-mode host, or
//! Marlin's), and compares every emitted motion line's duration with the original time
//! span it stands for.
use hfbf_gcode::control::track::Controller;
use hfbf_gcode::model::SimOptions;
use hfbf_gcode::plan::firmware::HostTiming;
use hfbf_gcode::plan::{plan_items_with, ItemSink, Law, PlanError, PlanItem};
use hfbf_gcode::profile::Profile;
use hfbf_gcode::shape::{shape_reader, ShapeOptions, TimeMapRecord};

struct Moves(Vec<(u64, f64, f64, f64)>);
impl ItemSink for Moves {
    fn item(&mut self, item: &PlanItem) -> Result<(), PlanError> {
        if let PlanItem::Move(pm) = item {
            let c = &pm.curve;
            self.0.push((
                pm.mv.line,
                c.duration_s,
                c.duration_s,
                pm.mv.max_velocity_mm_s,
            ));
        }
        Ok(())
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let input = std::fs::read(&args[1]).unwrap();
    let p = match args.get(3) {
        Some(path) => Profile::from_file(std::path::Path::new(path)).unwrap(),
        None => Profile::default_profile(),
    };
    let controllers =
        Controller::for_printer(args.get(2).map_or("fbs", |s| s.as_str()), &p).unwrap();
    let mut out = Vec::new();
    let mut map = Vec::new();
    let opts = ShapeOptions {
        controllers,
        tolerance_mm: hfbf_gcode::shape::DEFAULT_TOLERANCE_MM,
        sim: SimOptions::default(),
        max_deviation_mm: 5.0,
        settle_s: hfbf_gcode::shape::default_settle_s(&p),
        firmware_shaper: hfbf_gcode::shape::FirmwareShaperMode::Off,
    };
    shape_reader(&input[..], &p, &p, &opts, &mut out, &mut map, |_| {}).unwrap();
    let law = Law::firmware(&p, HostTiming::Batch);
    let (summary, moves) = plan_items_with(&out[..], &p, law, Moves(Vec::new())).unwrap();
    println!(
        "firmware ({}): {:.3} s, host {:?}",
        law.name(),
        summary.duration_s,
        summary.firmware_host
    );
    let mut recs = Vec::new();
    let mut r = &map[..];
    while let Some(x) = TimeMapRecord::read(&mut r).unwrap() {
        recs.push(x);
    }
    let text = String::from_utf8_lossy(&out);
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    let mut loss = Vec::new();
    let (mut want, mut got, mut extra) = (0.0, 0.0, 0.0);
    for (line, dur, _ve, _vmax) in &moves.0 {
        while i < recs.len() && recs[i].line_out < *line {
            i += 1;
        }
        if i < recs.len() && recs[i].line_out == *line {
            let w = recs[i].t_b_s - recs[i].t_a_s;
            want += w;
            got += dur;
            if w > 0.0 {
                loss.push((dur - w, *line, w, *dur));
            } else {
                extra += dur;
            }
        }
    }
    println!(
        "mapped lines: intended {want:.3} s, re-planned {got:.3} s; lines of rest and tails (no original time): {extra:.3} s"
    );
    let lost: f64 = loss.iter().filter(|l| l.0 > 0.0).map(|l| l.0).sum();
    let gained: f64 = loss.iter().filter(|l| l.0 < 0.0).map(|l| l.0).sum();
    println!("lines slower than intended: +{lost:.3} s, faster: {gained:.3} s");
    loss.sort_by(|a, b| b.0.total_cmp(&a.0));
    println!("most time gained:");
    for (l, line, w, d) in loss.iter().rev().take(6) {
        println!(
            "{:.4} s line {line}: intended {w:.4} got {d:.4}  {}  | prev {}",
            l,
            lines[*line as usize - 1],
            lines[*line as usize - 2]
        );
    }
    println!("most time lost:");
    for (l, line, w, d) in loss.iter().take(15) {
        println!(
            "+{:.4} s line {line}: intended {w:.4} got {d:.4}  {}  | prev {}",
            l,
            lines[*line as usize - 1],
            lines[*line as usize - 2]
        );
    }
}
