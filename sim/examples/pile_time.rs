//! Times pile generation alone (seeds FIRST..FIRST+COUNT, one thread) and
//! prints a checksum of the piles, so that two builds of the simulator
//! (profiles, codegen settings) can be compared on speed and checked to
//! compute the same piles. With OUT_DIR it then stores the piles there as a
//! pile cache (`sim::pile::PileCache`), outside the timing, for `rest_steps`
//! to measure their stability.
//! `cargo run -p sim --example pile_time -- OBJECTS COUNT [FIRST [OUT_DIR]]`
use sim::objects::ObjectSetSpec;
use sim::pile::{generate_pile, PileCache, PileConfig};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let set = ObjectSetSpec::parse(&args[1])
        .and_then(|s| s.load())
        .expect("objects");
    let n: u64 = args[2].parse().expect("count");
    let first: u64 = args.get(3).map_or(0, |s| s.parse().expect("first"));
    let cfg = PileConfig::default();
    let t = std::time::Instant::now();
    let piles: Vec<_> = (first..first + n)
        .map(|seed| generate_pile(&set, seed, &cfg).expect("pile"))
        .collect();
    let s = t.elapsed().as_secs_f64();
    // One CRC over every pile's bytes without its own trailing CRC (a CRC of
    // data followed by its CRC is the same constant for any data).
    let mut sum = crc32fast::Hasher::new();
    for p in &piles {
        let bytes = p.encode();
        sum.update(&bytes[..bytes.len() - 4]);
    }
    let steps: u64 = piles.iter().map(|p| p.physics_steps as u64).sum();
    println!(
        "{:.3} s/pile, {} steps/pile, {:.0} steps/s, checksum {sum:08x}",
        s / n as f64,
        steps / n,
        steps as f64 / s,
        sum = sum.finalize()
    );
    if let Some(dir) = args.get(4) {
        let cache = PileCache::new(dir, set, cfg).expect("the output pile directory");
        for p in &piles {
            cache.store(p).expect("store the pile");
        }
    }
}
