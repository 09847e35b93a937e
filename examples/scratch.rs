use isac_uav::channel::ChannelField;
use isac_uav::model::*;
use isac_uav::solver::joint::{slot_value, slot_arc, BeamRule};
use isac_uav::solver::beam::*;
fn main() {
    let sc = parse_scenario(r#"{"channel":{"model":"los"}}"#).unwrap();
    let sys = System::new(&sc);
    let f = ChannelField::new(&sys);
    let pts = [[9.964654454738493, 19.94900276607425]];
    for p in pts { 
        let (g,k) = slot_arc(&f, 5, p);
        println!("{:?} {:?} {:?} {:?}", p, slot_value(&f, BeamRule::Exact, 5, p), g, k);
        println!("{:?} tau_lo {}", arc_optimum(&g,&k), k.c/g.eve_gain_max);
        for dx in [-1e-3, 0.0, 1e-3] { let mut s = String::new(); for dy in [-1e-3,0.0,1e-3] { s += &format!("{:.9} ", slot_value(&f, BeamRule::Exact, 5, [p[0]+dx,p[1]+dy]).unwrap()); } println!("{s}"); }
    }
}
