fn main() {
    let set = sim::objects::ObjectSetSpec::parse(&std::env::args().nth(1).unwrap_or("ycb7".into())).unwrap().load().unwrap();
    let cfg = sim::pile::PileConfig::default();
    for seed in 0..5 {
        let t = std::time::Instant::now();
        let p = sim::pile::generate_pile(&set, seed, &cfg).unwrap();
        let vis: Vec<String> = p.objects.iter().map(|o| format!("{}:{:.2}@{:.2}", o.class, o.visibility, o.position[2])).collect();
        println!("seed {seed}: {:.3}s steps {} {:?}", t.elapsed().as_secs_f64(), p.physics_steps, vis);
    }
}
