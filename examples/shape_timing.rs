//! Where does a shaped file lose time when re-planned? `cargo run --release --example
//! shape_timing -- FILE.gcode [controller]`: shapes in memory, re-plans the result with the
//! limits it sets, and compares every emitted motion line's planned duration with the
//! original time span it stands for.
use hfbf_gcode::control::track::Controller;
use hfbf_gcode::model::SimOptions;
use hfbf_gcode::plan::{plan_items, ItemSink, PlanError, PlanItem};
use hfbf_gcode::profile::Profile;
use hfbf_gcode::shape::{firmware_profile, shape_reader, ShapeOptions, TimeMapRecord};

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
    let controller = Controller::from_name(args.get(2).map_or("fbs", |s| s.as_str())).unwrap();
    let p = Profile::default_profile();
    let mut out = Vec::new();
    let mut map = Vec::new();
    let opts = ShapeOptions {
        controller,
        tolerance_mm: 0.001,
        sim: SimOptions::default(),
        max_deviation_mm: 5.0,
        hold_rest_s: hfbf_gcode::shape::DEFAULT_HOLD_REST_S,
    };
    shape_reader(&input[..], &p, &p, &opts, &mut out, &mut map, |_| {}).unwrap();
    let fw = firmware_profile(&p);
    let (_, moves) = plan_items(&out[..], &fw, Moves(Vec::new())).unwrap();
    let mut recs = Vec::new();
    let mut r = &map[..];
    while let Some(x) = TimeMapRecord::read(&mut r).unwrap() {
        recs.push(x);
    }
    let text = String::from_utf8_lossy(&out);
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    let mut loss = Vec::new();
    let (mut want, mut got) = (0.0, 0.0);
    for (line, dur, _ve, _vmax) in &moves.0 {
        while i < recs.len() && recs[i].line_out < *line {
            i += 1;
        }
        if i < recs.len() && recs[i].line_out == *line {
            let w = recs[i].t_b_s - recs[i].t_a_s;
            want += w;
            got += dur;
            loss.push((dur - w, *line, w, *dur));
        }
    }
    println!("mapped lines: intended {want:.3} s, re-planned {got:.3} s");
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
