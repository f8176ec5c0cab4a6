//! Times pile generation alone (seeds FIRST..FIRST+COUNT, one thread) and
//! prints a checksum of the piles, so that two builds of the simulator
//! (profiles, codegen settings) can be compared on speed and checked to
//! compute the same piles.
//! `cargo run -p sim --example pile_time -- OBJECTS COUNT [FIRST]`
use sim::objects::ObjectSetSpec;
use sim::pile::{generate_pile, PileConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let set = ObjectSetSpec::parse(&args[1])
        .and_then(|s| s.load())
        .expect("objects");
    let n: u64 = args[2].parse().expect("count");
    let first: u64 = args.get(3).map_or(0, |s| s.parse().expect("first"));
    let cfg = PileConfig::default();
    let t = std::time::Instant::now();
    let mut sum = 0u32;
    let mut steps = 0u64;
    for seed in first..first + n {
        let p = generate_pile(&set, seed, &cfg).expect("pile");
        sum = sum.wrapping_add(crc32fast::hash(&p.encode()));
        steps += p.physics_steps as u64;
    }
    let s = t.elapsed().as_secs_f64();
    println!(
        "{:.3} s/pile, {} steps/pile, {:.0} steps/s, checksum {sum:08x}",
        s / n as f64,
        steps / n,
        steps as f64 / s
    );
}
