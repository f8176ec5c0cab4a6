//! The `safepicking` command line, run as a user would.

use std::path::Path;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_safepicking"))
}

/// `safepicking ARGS` with `args` split at whitespace and every `@NAME`
/// standing for `dir/NAME`.
fn run_in(dir: &Path, args: &str) -> (bool, String, String) {
    let args: Vec<String> = args
        .split_whitespace()
        .map(|a| match a.strip_prefix('@') {
            Some(name) => dir.join(name).to_str().unwrap().to_string(),
            None => a.to_string(),
        })
        .collect();
    run(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// The JSON document at `path`.
fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// Runs `safepicking bench ARGS --json FILE` (ARGS as for [`run_in`]) in
/// a temporary directory; checks that it succeeds, prints `line` and writes
/// every one of `keys` as a positive number; returns the JSON.
fn bench(args: &str, line: &str, keys: &[&str]) -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let (ok, stdout, stderr) = run_in(dir.path(), &format!("bench {args} --json @bench.json"));
    assert!(ok, "{stderr}");
    testkit::assert_contains(&stdout, &[line]);
    let v = read_json(&dir.path().join("bench.json"));
    for key in keys {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key}: {v}");
    }
    v
}

fn run(args: &[&str]) -> (bool, String, String) {
    let out = bin().args(args).output().expect("run safepicking");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The pile seeds of one `eval --json` row, in episode order.
fn result_seeds(row: &serde_json::Value) -> Vec<u64> {
    row["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["seed"].as_u64().unwrap())
        .collect()
}

#[test]
fn piles_generate_resumes_and_repairs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let (ok, stdout, stderr) = run(&[
        "piles", "generate", "--first", "9000", "--count", "3", "--out", out,
    ]);
    assert!(ok, "{stderr}");
    testkit::assert_contains(&stdout, &["3 generated, 0 already present"]);
    assert!(dir.path().join("piles.json").is_file());
    for s in 9000..9003 {
        assert!(dir.path().join(format!("pile-{s:05}.bin")).is_file());
    }
    // A rerun resumes: nothing to do. A corrupt file is regenerated.
    std::fs::write(dir.path().join("pile-09001.bin"), b"garbage").unwrap();
    std::fs::write(dir.path().join(".pile-09002.123.tmp"), b"left by a crash").unwrap();
    let (ok, stdout, _) = run(&[
        "piles", "generate", "--first", "9000", "--count", "3", "--out", out,
    ]);
    assert!(ok);
    testkit::assert_contains(&stdout, &["1 generated, 2 already present"]);
    assert!(!dir.path().join(".pile-09002.123.tmp").exists());
}

#[test]
fn eval_prints_the_table_and_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    let (ok, stdout, stderr) = run_in(
        dir.path(),
        "eval --method naive,heuristic --piles 9000..9006 --piles-dir @piles --json @eval.json --threads 2",
    );
    assert!(ok, "{stderr}");
    testkit::assert_contains(
        &stdout,
        &["| method | episodes | translation (m) | velocity (m/s)"],
    );
    testkit::assert_contains(&stdout, &["| naive |", "| heuristic |"]);
    let v = read_json(&json);
    let rows = v.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for r in rows {
        let n = r["episodes"].as_u64().unwrap();
        let failed: u64 = r["failures"]
            .as_object()
            .unwrap()
            .values()
            .map(|v| v.as_u64().unwrap())
            .sum();
        assert_eq!(n + failed, 6);
        assert!(
            r["translation"]["mean"].as_f64().is_some() && r["velocity"]["ci95"].as_f64().is_some()
        );
        assert_eq!(r["results"].as_array().unwrap().len() as u64, n);
    }
}

#[test]
fn bad_input_gives_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    let cases: [(&[&str], &str); 8] = [
        (
            &["eval", "--objects", "nope", "--piles-dir", d],
            "unknown object set \"nope\"",
        ),
        (
            &["eval", "--piles", "9010..9000", "--piles-dir", d],
            "is empty",
        ),
        (
            &["eval", "--method", "magic", "--piles-dir", d],
            "unknown method \"magic\"",
        ),
        (
            &[
                "piles", "generate", "--first", "9999", "--count", "5", "--out", d,
            ],
            "out of range",
        ),
        (
            &["eval", "--piles", "10000..10002", "--piles-dir", d],
            "out of range",
        ),
        (
            &[
                "eval",
                "--piles",
                "9000..18446744073709551615",
                "--piles-dir",
                d,
            ],
            "out of range",
        ),
        (
            &["eval", "--valid", "0", "--piles-dir", d],
            "at least one pile",
        ),
        (
            &["map", "--min-margin", "-0.5"],
            "--min-margin -0.5 must be a finite number >= 0",
        ),
    ];
    for (args, want) in cases {
        let (ok, _, stderr) = run(args);
        assert!(!ok, "{args:?} should fail");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    // A malformed mesh directory names the file.
    let mesh = dir.path().join("meshes/Thing");
    std::fs::create_dir_all(&mesh).unwrap();
    std::fs::write(mesh.join("model.urdf"), "<robot><link name='x'>").unwrap();
    let (ok, _, stderr) = run(&[
        "eval",
        "--objects",
        dir.path().join("meshes").to_str().unwrap(),
        "--piles-dir",
        d,
    ]);
    assert!(!ok);
    testkit::assert_contains(&stderr, &["Thing/model.urdf", "XML"]);
}

#[test]
fn bench_sim_writes_the_documented_keys() {
    let v = bench(
        "sim --piles 1 --episodes 1 --piles-dir @piles",
        "arm sweep (steps/s)",
        &[
            "pile_s",
            "pile_steps_per_s",
            "sweep_steps_per_s",
            "episode_s",
            "rest_steps_per_s",
        ],
    );
    assert!(v["pybullet"].is_null(), "no anchor asked for: {v}");
    assert_eq!(
        v["joint_speed_norm"], "l2",
        "the reference's arm speed by default: {v}"
    );
}

#[test]
fn bench_map_writes_the_documented_keys() {
    let v = bench(
        "map --views 3 --width 64",
        "| map (s) |",
        &["map_s", "views", "rays_per_s", "objects"],
    );
    assert_eq!(v["views"], 3);
    let (ok, _, stderr) = run(&["bench", "map", "--views", "0"]);
    assert!(!ok);
    testkit::assert_contains(&stderr, &["--views must be at least 1"]);
}

#[test]
fn map_shows_the_mapped_pile_against_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, stdout, stderr) = run_in(
        dir.path(),
        "map --seed 9000 --views 10 --json @map.json --png @map.png",
    );
    assert!(ok, "{stderr}");
    testkit::assert_contains(
        &stdout,
        &[
            "pile 9000: 8 objects",
            "| mapped | class |",
            "heightmap of the bin",
        ],
    );
    let v = read_json(&dir.path().join("map.json"));
    let objects = v["objects"].as_array().unwrap();
    assert_eq!(
        objects.len() as u64,
        v["quality"]["mapped"].as_u64().unwrap()
    );
    assert!(v["quality"]["detected"].as_u64().unwrap() >= 5, "{v}");
    assert!(v["heightmap_mean_error"].as_f64().unwrap() < 0.02, "{v}");
    assert!(std::fs::metadata(dir.path().join("map.png")).unwrap().len() > 1000);
    let (ok, _, stderr) = run(&["map", "--views", "0"]);
    assert!(!ok);
    testkit::assert_contains(&stderr, &["--views must be at least 1"]);
}

#[test]
fn eval_with_mapped_perception_reports_the_mapping_quality() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, stdout, stderr) = run_in(
        dir.path(),
        "eval --method heuristic,learned --perception mapped,truth --valid 2 --piles 9000..9100 --piles-dir @piles --json @eval.json --threads 2",
    );
    assert!(ok, "{stderr}");
    testkit::assert_contains(
        &stdout,
        &[
            "perception mapped, truth",
            "heightmap change (cm^2)",
            "| heuristic [mapped] |",
            "| heuristic [truth] |",
            "Mapping on the same",
            "| piles | visible objects | detected (recall) |",
        ],
    );
    // Every method under both perceptions, on the same piles.
    let rows = read_json(&dir.path().join("eval.json"));
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 4);
    for r in &rows[1..] {
        assert_eq!(result_seeds(r), result_seeds(&rows[0]));
    }
    let q = read_json(&dir.path().join("eval.mapping.json"));
    let q = q.as_object().unwrap();
    assert_eq!(q.len(), result_seeds(&rows[0]).len());
    for m in q.values() {
        assert!(m["detected"].as_u64().unwrap() <= m["visible"].as_u64().unwrap());
    }
    let (ok, _, stderr) = run_in(
        dir.path(),
        "eval --perception mapped --noise --piles 9000..9001 --piles-dir @piles",
    );
    assert!(!ok);
    testkit::assert_contains(&stderr, &["--perception mapped has its own noise"]);
}

#[test]
fn bench_sim_refuses_the_pybullet_anchor_on_the_built_in_set() {
    let (ok, _, stderr) = run(&["bench", "sim", "--piles", "1", "--pybullet", "python3"]);
    assert!(!ok);
    testkit::assert_contains(&stderr, &["needs a mesh directory"]);
}

#[test]
fn bench_learner_writes_the_documented_keys() {
    let v = bench(
        "learner --model conv --batch 8 --updates 1 --device cpu",
        "| update (s) |",
        &["update_s", "updates_per_s", "act_s"],
    );
    // The bf16 keys are numbers where the CPU has AMX-BF16, null elsewhere.
    let amx = qnet::fused::Isa::amx_bf16().is_some();
    for key in ["target_bf16_s", "update_bf16_s", "bf16_greedy_agreement"] {
        if amx {
            assert!(v[key].as_f64().unwrap() > 0.0, "{key}: {v}");
        } else {
            assert!(v[key].is_null(), "{key} without AMX: {v}");
        }
    }
    let (ok, _, stderr) = run(&["bench", "learner", "--model", "transformer-xl"]);
    assert!(!ok && stderr.contains("unknown model"), "{stderr}");
    let (ok, _, stderr) = run(&["bench", "learner", "--device", "tpu"]);
    assert!(!ok && stderr.contains("unknown device"), "{stderr}");
}

/// Every method on the same evaluation set (the first valid piles), the
/// shipped fusion-lite policy among them; the table, the JSON and the bar
/// chart say the same.
#[test]
fn every_method_evaluates_on_the_same_valid_piles_and_table_and_json_agree() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    let png = dir.path().join("eval.png");
    let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/policies/fusion-lite");
    let (ok, stdout, stderr) = run_in(
        dir.path(),
        &format!(
            "eval --method naive,heuristic,rrt-connect,learned --checkpoint {shipped} --valid 4 \
             --piles-dir @piles --json @eval.json --png @eval.png --threads 2"
        ),
    );
    assert!(ok, "{stderr}");
    let v = read_json(&json);
    let rows = v.as_array().unwrap();
    assert_eq!(rows.len(), 4);
    let first = result_seeds(&rows[0]);
    assert_eq!(first.len(), 4, "4 valid piles, all evaluated");
    for r in rows {
        assert_eq!(result_seeds(r), first, "{} saw other piles", r["method"]);
        assert_eq!(r["episodes"].as_u64(), Some(4));
        // The table's row carries the JSON's numbers.
        let method = r["method"].as_str().unwrap();
        let stat = |k: &str| {
            format!(
                "{:.3} ± {:.3}",
                r[k]["mean"].as_f64().unwrap(),
                r[k]["ci95"].as_f64().unwrap()
            )
        };
        let line = stdout
            .lines()
            .find(|l| l.starts_with(&format!("| {method} |")))
            .unwrap_or_else(|| panic!("no row for {method}:\n{stdout}"));
        assert!(
            line.contains(&stat("translation")) && line.contains(&stat("velocity")),
            "{line} against {r}"
        );
        let out = format!("{:.1} %", 100.0 * r["target_out_rate"].as_f64().unwrap());
        testkit::assert_contains(line, &[&out]);
        // Extraction and suction loss are part of every row, and whether the
        // method extracts less often than Heuristic on these piles.
        let lost = r["suction_lost_rate"].as_f64().unwrap();
        testkit::assert_contains(line, &[&format!("{:.1} %", 100.0 * lost)]);
        assert_eq!(lost, 0.0, "the default grasp holds");
        let below = r["extracts_less_than_heuristic"].as_bool().unwrap();
        assert_eq!(below, line.contains("(below Heuristic)"), "{line}");
    }
    testkit::assert_contains(&stdout, &["| extracted | suction lost |"]);
    // The split by part of the episode: a second table, and in the JSON
    // parts whose means add up to the method's.
    testkit::assert_contains(
        &stdout,
        &["| method | translation: extraction | lift | home | velocity: extraction |"],
    );
    for r in rows {
        for k in ["translation", "velocity"] {
            let parts: f64 = ["extraction", "lift", "home"]
                .iter()
                .map(|p| r["by_phase"][p][k]["mean"].as_f64().unwrap())
                .sum();
            let total = r[k]["mean"].as_f64().unwrap();
            assert!(
                (parts - total).abs() < 1e-4 * (1.0 + total),
                "{k}: {parts} vs {total} in {r}"
            );
        }
    }
    // Every method against Heuristic pile by pile: on the same piles the
    // mean of the differences is the difference of the means.
    let h = rows.iter().find(|r| r["method"] == "heuristic").unwrap();
    testkit::assert_contains(
        &stdout,
        &["| method | translation minus Heuristic (m) | change |"],
    );
    for r in rows {
        let p = &r["vs_heuristic"];
        assert_eq!(p["piles"].as_u64(), Some(4), "{r}");
        let d = |k: &str| r[k]["mean"].as_f64().unwrap() - h[k]["mean"].as_f64().unwrap();
        for k in ["translation", "velocity"] {
            let paired = p[k]["mean"].as_f64().unwrap();
            assert!(
                (paired - d(k)).abs() < 1e-5,
                "{k}: {paired} vs {} in {r}",
                d(k)
            );
        }
        if r["method"] != "heuristic" {
            let method = r["method"].as_str().unwrap();
            let row = format!(
                "| {method} | {:+.3} ± {:.3} |",
                p["translation"]["mean"].as_f64().unwrap(),
                p["translation"]["ci95"].as_f64().unwrap()
            );
            testkit::assert_contains(&stdout, &[&row]);
        }
    }
    assert!(rows[3]["method"]
        .as_str()
        .unwrap()
        .starts_with("learned:fusion-lite@"));
    // evaluation/paired.py (the seeds' means in EVALUATION.md) gives the
    // JSON's paired numbers for one row against Heuristic.
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/evaluation/paired.py");
    let out = std::process::Command::new("python3")
        .args([script, json.to_str().unwrap(), "fusion-lite", "heuristic"])
        .output()
        .expect("python3 runs");
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{printed}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for k in ["translation", "velocity"] {
        let line = printed
            .lines()
            .find(|l| l.starts_with(&format!("{k}: ")))
            .unwrap_or_else(|| panic!("no {k} in {printed}"));
        let nums: Vec<f64> = line[k.len() + 2..]
            .split([' ', '±'])
            .filter_map(|w| w.parse().ok())
            .take(2)
            .collect();
        assert_eq!(nums.len(), 2, "{line}");
        let p = &rows[3]["vs_heuristic"][k];
        for (got, want) in nums.iter().zip([&p["mean"], &p["ci95"]]) {
            assert!(
                (got - want.as_f64().unwrap()).abs() < 1.5e-3,
                "{line} against {p}"
            );
        }
        testkit::assert_contains(line, &["over 4 piles"]);
    }
    let fallback = rows[2]["fallback_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&fallback));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
}

/// Every shipped policy (`policies/*`, the four network variants among
/// them) loads and evaluates greedily on the same few valid piles.
#[test]
fn every_shipped_policy_loads_and_evaluates() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("policies");
    let mut shipped: Vec<std::path::PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    shipped.sort();
    let mut kinds = std::collections::BTreeSet::new();
    for dir in &shipped {
        let newest = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.join("DONE").is_file())
            .max()
            .unwrap_or_else(|| panic!("{} holds no complete checkpoint", dir.display()));
        let state: serde_json::Value =
            serde_json::from_slice(&std::fs::read(newest.join("state.json")).unwrap()).unwrap();
        kinds.insert(state["net"]["kind"].as_str().unwrap().to_string());
    }
    for kind in ["conv", "fusion", "fusion-lite", "pose"] {
        assert!(kinds.contains(kind), "no shipped {kind} policy: {kinds:?}");
    }
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    let list = shipped
        .iter()
        .map(|p| p.to_str().unwrap())
        .collect::<Vec<_>>()
        .join(",");
    let (ok, _, stderr) = run(&[
        "eval",
        "--method",
        "learned",
        "--checkpoint",
        &list,
        "--valid",
        "2",
        "--piles-dir",
        dir.path().join("piles").to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--threads",
        "2",
    ]);
    assert!(ok, "{stderr}");
    let v = read_json(&json);
    let rows = v.as_array().unwrap();
    assert_eq!(rows.len(), shipped.len());
    let mut seeds = None;
    for (row, dir) in rows.iter().zip(&shipped) {
        let name = dir.file_name().unwrap().to_str().unwrap();
        let method = row["method"].as_str().unwrap();
        assert!(method.starts_with(&format!("learned:{name}@")), "{method}");
        assert_eq!(row["episodes"].as_u64(), Some(2), "{method}");
        let s = result_seeds(row);
        assert_eq!(seeds.get_or_insert_with(|| s.clone()), &s, "{method}");
    }
}

#[test]
fn serve_stops_after_its_grace_period_while_a_client_holds_an_idle_connection() {
    use std::time::{Duration, Instant};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut cmd = testkit::policy_server(
        env!("CARGO_BIN_EXE_safepicking"),
        &root.join("policies/fusion-lite"),
        "",
    );
    cmd.args(["--shutdown-grace-s", "1"]);
    // Its stdout stays open (`_out`) for what it prints at shutdown.
    let testkit::Announced {
        mut child,
        out: _out,
        values,
    } = testkit::spawn_announcing(cmd, &["policy listening on "]);
    let addr = format!("http://{}", values[0]);
    // A client that connects, asks once, and then keeps its connection idle.
    let mut client = policy::client::PolicyClient::connect(&addr, None, None).unwrap();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
    let obs = qnet::batch::synthetic_observation(&mut rng, 4, 7);
    client.act(&obs, &[], false).unwrap();
    let t = Instant::now();
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGTERM) }, 0);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t.elapsed() > Duration::from_secs(15) {
            let _ = child.kill();
            panic!("the server did not stop within 15 s of SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status}");
    assert!(
        t.elapsed() >= Duration::from_millis(900),
        "{:?}",
        t.elapsed()
    );
    drop(client);
    // A grace period that cannot be waited out is refused.
    let (ok, _, err) = run(&["serve", "--shutdown-grace-s", "nan"]);
    assert!(!ok && err.contains("--shutdown-grace-s"), "{err}");
}

#[test]
fn robot_dry_runs_executes_on_the_kinematic_arm_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let (ok, _, stderr) = run_in(dir.path(), "piles scene --seed 9000 --out @scene.json");
    assert!(ok, "{stderr}");

    // A dry run: the plan, the checks, the stages; nothing executed.
    let (ok, stdout, stderr) = run_in(dir.path(), "robot --scene @scene.json --record @dry.json");
    assert!(ok, "{stderr}");
    testkit::assert_contains(
        &stdout,
        &[
            "plan from policies/fusion-lite",
            "checks passed",
            "| extraction |",
            "outcome: Planned",
        ],
    );
    let v = read_json(&dir.path().join("dry.json"));
    assert_eq!(v["outcome"], "planned");
    assert!(v["stages"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["executed"].is_null()));
    assert!(!v["plan"]["steps"].as_array().unwrap().is_empty());
    assert!(v["heightmap_difference"]["predicted_area"]
        .as_f64()
        .is_some());
    assert!(v["heightmap_difference"]["measured_area"].is_null());

    // Executed on the simulator's kinematic arm.
    let (ok, stdout, stderr) = run_in(
        dir.path(),
        "robot --scene @scene.json --arm fr3 --address kinematic --execute --record @run.json",
    );
    assert!(ok, "{stderr}");
    testkit::assert_contains(&stdout, &["outcome: Completed"]);
    testkit::assert_contains(&stderr, &["the suction is simulated"]);
    let v = read_json(&dir.path().join("run.json"));
    assert_eq!(v["outcome"], "completed");
    assert_eq!(v["config"]["arm"]["kind"], "fr3");
    assert_eq!(v["suction"], "off");

    // The scene from the mapping pipeline.
    let (ok, stdout, stderr) = run_in(dir.path(), "robot --map-seed 9003 --record @mapped.json");
    assert!(ok, "{stderr}");
    testkit::assert_contains(&stderr, &["mapped:"]);
    testkit::assert_contains(&stdout, &["outcome: Planned"]);
    let v = read_json(&dir.path().join("mapped.json"));
    assert!(v["scene"]["source"]
        .as_str()
        .unwrap()
        .contains("mapping of pile 9003"));

    // Bad input: clear errors, no panic, nothing moved.
    std::fs::write(
        dir.path().join("bad.json"),
        r#"{"objects": [{"class": "Nope", "pose": [0.5, 0, 0.1, 0, 0, 0, 1]}], "target": 0}"#,
    )
    .unwrap();
    std::fs::write(
        dir.path().join("far.json"),
        r#"{"objects": [{"class": 0, "pose": [0.5, 0, 0.1, 0, 0, 0, 1]}], "target": 3}"#,
    )
    .unwrap();
    for (args, want) in [
        ("robot --scene @scene.json --execute", "--execute needs --address"),
        ("robot --scene @bad.json", "unknown class \"Nope\""),
        ("robot --scene @far.json", "target 3 but only 1 objects"),
        ("robot --scene @scene.json --speed 2", "--speed 2 must be in (0, 1]"),
        ("robot", "--scene FILE or --map-seed SEED"),
        ("robot --scene @scene.json --workspace 1,2,3", "expected xmin,ymin,zmin"),
        (
            "robot --scene @scene.json --workspace 0.1,-0.5,0,0.9,0.5,0.3 --address kinematic --execute --record @refused.json",
            "leaves the workspace box",
        ),
    ] {
        let (ok, _, stderr) = run_in(dir.path(), args);
        assert!(!ok, "{args} should fail");
        assert!(stderr.contains(want), "{args}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args}: {stderr}");
    }
    assert_eq!(
        read_json(&dir.path().join("refused.json"))["outcome"],
        "refused"
    );
}

#[test]
fn curves_draws_several_runs_in_one_chart_and_names_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    for (run, t) in [("a", [1.2, 0.7, 0.6]), ("b", [1.3, 0.8, 0.5])] {
        let run = dir.path().join(run);
        std::fs::create_dir_all(&run).unwrap();
        let mut csv =
            "iteration,episodes,translation,velocity,target_out_rate,failures\n".to_string();
        for (k, t) in t.iter().enumerate() {
            csv += &format!("{},41,{t},2.0,1.0,9\n", k * 500);
        }
        std::fs::write(run.join("eval.csv"), csv).unwrap();
    }
    let d = dir.path().to_str().unwrap();
    let (ok, _, stderr) = run_in(
        dir.path(),
        &format!("curves --run seed0={d}/a --run seed1={d}/b/eval.csv --png @c.png"),
    );
    assert!(ok, "{stderr}");
    let png = std::fs::read(dir.path().join("c.png")).unwrap();
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "{} bytes",
        png.len()
    );
    for (args, want) in [
        ("curves --run @a --png @x.png", "expected LABEL=RUN_DIR"),
        (
            "curves --run a={d}/missing --png @x.png",
            "missing/eval.csv: No such file",
        ),
        (
            "curves --run a={d}/a --column loss --png @x.png",
            "unknown eval.csv column \"loss\"",
        ),
    ] {
        let args = args.replace("{d}", d);
        let (ok, _, stderr) = run_in(dir.path(), &args);
        assert!(!ok, "{args}");
        assert!(stderr.contains(want), "{args}: {stderr}");
        // The cause is said once.
        assert!(stderr.matches("No such file").count() <= 1, "{stderr}");
    }
}
