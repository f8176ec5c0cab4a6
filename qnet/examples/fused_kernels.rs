//! Times the fused scoring kernels (BENCHMARKS.md, "Fused CPU kernels"):
//!
//! * `cargo run -p qnet --example fused_kernels -- [threads] [objects] [fast]`:
//!   one `fusion` target max at batch 128 over 729 motions, the kernels
//!   alone (no encoder), seconds and GFLOP/s, every instruction set the CPU
//!   has, the bf16 option included (`fast`: the fastest exact one only;
//!   `avx512`, `amxbf16`, ...: that one);
//! * `... -- gemm`: the matrix-product kernels alone on 96-row blocks;
//! * `... -- conv`: the fused heightmap encoder on one target max's maps;
//! * `... -- act`: one action choice of every network, libtorch and fused,
//!   on one and two threads.

use std::time::Instant;

use qnet::fused::{Isa, Reduce, TokenInputs};
use qnet::{ModelKind, NetConfig, QNet};
use sim::actions::ActionSetKind;
use tch::Device;

fn main() {
    if std::env::args().nth(1).as_deref() == Some("gemm") {
        for isa in all_isas() {
            for (k, n) in [(32, 96), (32, 32), (32, 64), (64, 32)] {
                let reps = 20000;
                let s = qnet::fused::time_gemm(isa, 96, k, n, reps);
                let flop = 2.0 * (96 * k * n * reps) as f64;
                println!("{isa:?} gemm 96x{k}x{n}: {:.1} GFLOP/s", flop / s / 1e9);
            }
        }
        return;
    }
    if std::env::args().nth(1).as_deref() == Some("conv") {
        // The heightmap encoder of one target max (128 maps), fused.
        tch::manual_seed(0);
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let enc = qnet::layers::ConvEncoder::new(&(vs.root() / "conv"), 2);
        let size = sim::observation::HEIGHTMAP_SIZE as i64;
        let x = tch::Tensor::rand([128, 2, size, size], (tch::Kind::Float, Device::Cpu));
        for _ in 0..8 {
            let t = Instant::now();
            let _ = enc.forward_eval(&x, 2);
            println!(
                "fused encoder, 128 maps, 2 threads: {:.4} s",
                t.elapsed().as_secs_f64()
            );
        }
        return;
    }
    if std::env::args().nth(1).as_deref() == Some("act") {
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let o = qnet::batch::synthetic_observation(&mut rng, 8, 7);
        for kind in ModelKind::ALL {
            let mut net = QNet::new(NetConfig::new(kind, ActionSetKind::Paper), Device::Cpu);
            for threads in [1, 2] {
                tch::set_num_threads(threads);
                for sc in [qnet::Scoring::Libtorch, qnet::Scoring::Fused(Isa::detect())] {
                    net.set_scoring(sc);
                    let _ = net.q_values_one(&o).unwrap();
                    let t = Instant::now();
                    for _ in 0..50 {
                        let _ = net.q_values_one(&o).unwrap();
                    }
                    println!(
                        "{kind} {threads} threads {sc:?}: {:.2} ms",
                        t.elapsed().as_secs_f64() * 20.0
                    );
                }
            }
        }
        return;
    }
    let mut args = std::env::args().skip(1);
    let threads: usize = args.next().map_or(2, |s| s.parse().expect("threads"));
    let objects: usize = args.next().map_or(8, |s| s.parse().expect("objects"));
    tch::manual_seed(0);
    let net = QNet::new(
        NetConfig::new(ModelKind::Fusion, ActionSetKind::Paper),
        Device::Cpu,
    );
    let tn = net.fused_token_net().expect("fusion is a token network");
    let (b, m) = (128usize, 729usize);
    let mut x = 0u32;
    let mut rnd = move || {
        x = x.wrapping_mul(1664525).wrapping_add(1013904223);
        (x >> 8) as f32 / (1u32 << 24) as f32 - 0.5
    };
    let pre: Vec<f32> = (0..b * 8 * 32).map(|_| rnd()).collect();
    let mix: Vec<f32> = (0..b * 32).map(|_| rnd()).collect();
    let act: Vec<f32> = (0..m * 32).map(|_| rnd()).collect();
    let mask: Vec<bool> = (0..b * 8).map(|i| i % 8 < objects).collect();
    let inp = TokenInputs {
        b,
        pre: &pre,
        mix: Some(&mix),
        mask: &mask,
        act: &act,
        m,
    };
    let flop = 2.0
        * (b * m * objects) as f64
        * (32.0 * 32.0 + 4.0 * (8192.0 + 2.0 * 32.0 * objects as f64));
    let isas = match args.next().as_deref() {
        Some("fast") => vec![Isa::detect()],
        Some(name) => all_isas()
            .into_iter()
            .filter(|i| format!("{i:?}").eq_ignore_ascii_case(name))
            .collect(),
        None => all_isas(),
    };
    for isa in isas {
        let _ = tn.score(&inp, Reduce::Max, isa, threads);
        let t = Instant::now();
        let reps = 3;
        for _ in 0..reps {
            let _ = tn.score(&inp, Reduce::Max, isa, threads);
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        println!(
            "{isa:?} threads {threads} objects {objects}: {s:.4} s, {:.1} GFLOP/s",
            flop / s / 1e9
        );
    }
}

/// Every instruction set this CPU has, fastest exact first, the bf16
/// option last.
fn all_isas() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2Fma, Isa::Portable, Isa::AmxBf16]
        .into_iter()
        .filter(|i| i.supported())
        .collect()
}
