//! In-process stage benchmark: the HTTP front end's JSON decoding and encoding, the gRPC
//! front end's protobuf decoding and encoding (with their conversions), validation,
//! preprocessing, inference, postprocessing, a whole completion and the whole of what the HTTP
//! handler does (JSON body to JSON body), at 1, 8, 64, 512 and 4096 poses a call, on real
//! held-out poses; and the
//! same stages at 1 pose with a gap before every call (`IDLE_GAP`), as a server sees them
//! under a moderate open-loop load: a hot loop keeps caches, branch predictors and the CPU's
//! clock warm, which one call per millisecond does not. The gap is slept (the thread leaves
//! the CPU, which may halt: what a server does between requests) and, to tell the two causes
//! apart, spun (the CPU stays busy with this thread: only the time passes); and asleep with
//! the server's keeper on (`--keep-warm-us`, which runs the model when it has been idle that
//! long).
//!
//! Run: `cargo bench --bench pipeline` (add `-- --quick` for a short pass, `-- --model
//! models/sdr-gain-paper` for the paper model instead of the default one, `-- --keep-warm-us
//! N` for the keeper's period, default 200, `-- --json PATH` for the result file, default
//! `target/bench/pipeline.json`). Prints the settings and one
//! table: per call and per pose, median and p99, and poses per second at the median.

#[path = "../tests/common/mod.rs"]
mod common;

use std::{
    path::PathBuf,
    time::{Duration, Instant},
};

use sdr_gain::{
    CompleteRequest, Core, CoreConfig, Metrics,
    batcher::BatcherConfig,
    core::{Pose, validate},
    grpc::{answer, codec, convert, pb},
    json::{parse_json, parse_tracked},
    layout::{Keypoint, Layout},
};
use serde::Deserialize;
use serde_json::json;

/// The server's allocator (src/main.rs), so that allocation costs are the server's.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

const BATCHES: [usize; 5] = [1, 8, 64, 512, 4096];

/// The idle time before each call of the idle-gap cells (one call per ~millisecond, as at
/// 1,000 req/s open loop).
const IDLE_GAP: Duration = Duration::from_millis(1);

/// The golden fixture file's cases, as far as the benchmark needs them.
#[derive(Deserialize)]
struct Golden {
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    keypoints: Vec<Keypoint>,
    #[serde(default)]
    bbox: Option<[f64; 4]>,
    parts: std::collections::HashMap<String, PartCase>,
}

#[derive(Deserialize)]
struct PartCase {
    status: String,
}

/// Real test poses (OpenPose-18) for which every part of the model needs to run (the worst
/// case: one session run per part over every pose).
fn poses(model_dir: &std::path::Path) -> Vec<Pose> {
    // the fixture file of that model (tests/golden.rs); a model that is not shipped (such as
    // scripts/bench_widths.py's) takes the default model's poses
    let path = common::fixture_of(model_dir)
        .unwrap_or_else(|| common::repo_root().join("tests/fixtures/golden.json"));
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let golden: Golden = serde_json::from_str(&text).expect("golden fixture file");
    let poses: Vec<Pose> = golden
        .cases
        .into_iter()
        .filter(|c| c.parts.values().all(|p| p.status == "imputed"))
        .map(|c| Pose {
            keypoints: c.keypoints,
            // two cases in three of a box model's fixtures carry the person box
            bbox: c.bbox,
        })
        .collect();
    assert!(!poses.is_empty(), "no fixture case with every part imputed");
    poses
}

/// The body a client POSTs to `/v1/complete` for `req` (its poses as the fixtures hold them).
fn request_body(req: &CompleteRequest) -> Vec<u8> {
    let poses: Vec<_> = req
        .poses
        .iter()
        .map(|p| match p.bbox {
            Some(b) => json!({"keypoints": p.keypoints, "bbox": b}),
            None => json!({"keypoints": p.keypoints}),
        })
        .collect();
    serde_json::to_vec(&json!({"layout": "openpose18", "poses": poses})).expect("json")
}

/// The message a gRPC client sends for `req`, encoded.
fn request_message(req: &CompleteRequest) -> Vec<u8> {
    let poses = req
        .poses
        .iter()
        .map(|p| pb::Pose {
            keypoints: p.keypoints.iter().map(convert::keypoint_pb).collect(),
            bbox: p.bbox.map(|[x_min, y_min, x_max, y_max]| pb::BoundingBox {
                x_min,
                y_min,
                x_max,
                y_max,
            }),
        })
        .collect();
    let message = pb::CompleteRequest {
        layout: pb::Layout::Openpose18 as i32,
        min_confidence: 0.0,
        poses,
    };
    prost::Message::encode_to_vec(&message)
}

fn request(poses: &[Pose], n: usize) -> CompleteRequest {
    CompleteRequest {
        layout: Layout::Openpose18,
        min_confidence: 0.0,
        poses: poses.iter().cycle().take(n).cloned().collect(),
    }
}

/// What comes before each call of a cell.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Gap {
    /// Nothing: back to back (the hot loop).
    None,
    /// [`IDLE_GAP`] asleep.
    Sleep,
    /// [`IDLE_GAP`] spinning on the clock.
    Spin,
}

impl Gap {
    fn label(self) -> String {
        let ms = IDLE_GAP.as_millis();
        match self {
            Gap::None => "—".into(),
            Gap::Sleep => format!("{ms} ms sleep"),
            Gap::Spin => format!("{ms} ms spin"),
        }
    }
}

/// Per-call times of one (stage, batch) cell.
struct Cell {
    stage: String,
    batch: usize,
    gap: Gap,
    times: Vec<Duration>,
}

impl Cell {
    fn quantile(&self, q: f64) -> Duration {
        let mut t = self.times.clone();
        t.sort();
        t[((t.len() - 1) as f64 * q).round() as usize]
    }
}

/// Calls `f` for about `budget` (at least `min_iters` times) after a warm-up, timing each call.
fn measure(budget: Duration, min_iters: usize, mut f: impl FnMut()) -> Vec<Duration> {
    let warm = Instant::now();
    while warm.elapsed() < budget / 10 {
        f();
    }
    let mut times = Vec::new();
    let start = Instant::now();
    while start.elapsed() < budget || times.len() < min_iters {
        let t = Instant::now();
        f();
        times.push(t.elapsed());
    }
    times
}

/// Calls `f` `iters` times, each after [`IDLE_GAP`] asleep or spinning, timing only the
/// calls.
fn measure_gaps(gap: Gap, iters: usize, mut f: impl FnMut()) -> Vec<Duration> {
    for _ in 0..3 {
        f();
    }
    (0..iters)
        .map(|_| {
            if gap == Gap::Spin {
                let until = Instant::now() + IDLE_GAP;
                while Instant::now() < until {
                    std::hint::spin_loop();
                }
            } else {
                std::thread::sleep(IDLE_GAP);
            }
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect()
}

fn core(model_dir: &std::path::Path, batcher: BatcherConfig) -> Core {
    let config = CoreConfig {
        batcher,
        max_poses_per_request: 4096,
    };
    Core::new(
        common::load_model_from(model_dir.to_path_buf()),
        config,
        Metrics::new(),
    )
    .expect("core")
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let json_path = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/bench/pipeline.json")
        });
    let budget = Duration::from_millis(if quick { 150 } else { 1000 });
    // --model DIR: another shipped model (default: the default model, models/sdr-gain-coco)
    let model_dir = args
        .iter()
        .position(|a| a == "--model")
        .and_then(|i| args.get(i + 1))
        .map(|d| common::repo_root().join(d))
        .unwrap_or_else(common::model_dir);

    let keep_warm = Duration::from_micros(
        args.iter()
            .position(|a| a == "--keep-warm-us")
            .and_then(|i| args.get(i + 1))
            .map(|v| v.parse().expect("--keep-warm-us: microseconds"))
            .unwrap_or(200),
    );

    let poses = poses(&model_dir);
    let defaults = BatcherConfig::default();
    let batched = core(&model_dir, defaults.clone());
    let queued = core(
        &model_dir,
        BatcherConfig {
            inline_max_poses: 0,
            ..defaults.clone()
        },
    );
    let kept_warm_config = BatcherConfig {
        keep_warm,
        ..defaults.clone()
    };
    let warm_stage = format!("complete, kept warm ({} µs)", keep_warm.as_micros());
    let model = common::load_model_from(model_dir.clone());
    let mut sessions = model.sessions().expect("sessions");
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!("sdr-gain in-process pipeline benchmark");
    println!(
        "  model {}, ONNX Runtime {} ({}), CPU provider",
        batched.info().id,
        model.ort_build_info,
        model.ort_library.display()
    );
    println!(
        "  intra-op threads 1, inter-op threads 1, inference threads {}, max batch {}, \
         inline up to {} poses, {} CPUs; {} real held-out poses with every part imputed",
        defaults.threads,
        defaults.max_batch,
        defaults.inline_max_poses,
        cpus,
        poses.len()
    );
    println!("  times per call (one thread calls, one at a time); per pose = per call / batch");

    let idle_iters = if quick { 200 } else { 1000 };
    let mut cells = Vec::new();
    // every batch back to back, then 1 pose after sleeping and after spinning gaps
    let plan = BATCHES
        .iter()
        .map(|&n| (n, Gap::None))
        .chain([(1, Gap::Sleep), (1, Gap::Spin)]);
    for (n, gap) in plan {
        let req = request(&poses, n);
        let mut cell = |stage: &str, f: &mut dyn FnMut()| {
            let times = match gap {
                Gap::None => measure(budget, 20, f),
                _ => measure_gaps(gap, idle_iters, f),
            };
            cells.push(Cell {
                stage: stage.to_owned(),
                batch: n,
                gap,
                times,
            });
        };
        // the HTTP front end's own work on either side of the core: the request's JSON in,
        // the answer's JSON out (a refused request does neither)
        let body = request_body(&req);
        cell("decode JSON request", &mut || {
            std::hint::black_box(parse_json::<CompleteRequest>(&body).expect("request"));
        });
        // what a refused body costs on top (parse_json's second pass); before 2026-12-21
        // every body was parsed this way
        cell("decode JSON request, path tracked", &mut || {
            std::hint::black_box(parse_tracked::<CompleteRequest>(&body).expect("request"));
        });
        let answer = batched.complete_blocking(&req).expect("complete");
        cell("encode JSON answer", &mut || {
            std::hint::black_box(serde_json::to_vec(&answer).expect("answer"));
        });
        // the gRPC front end's: the message in (decoded as the codec does, then converted),
        // the answer out (converted, then encoded as the codec does)
        let message = request_message(&req);
        cell("decode protobuf request", &mut || {
            let m = <pb::CompleteRequest as prost::Message>::decode(message.as_slice());
            std::hint::black_box(convert::from_pb(m.expect("message")).expect("request"));
        });
        cell("encode protobuf answer", &mut || {
            std::hint::black_box(answer::Answer::new(&answer));
        });
        // the same bytes through the generated message (the server's way before 2026-12-22)
        let mut scratch = Vec::new();
        cell("encode protobuf answer, generated message", &mut || {
            codec::encode_into(&convert::to_pb(&answer), &mut scratch);
            std::hint::black_box(&scratch);
        });
        cell("validate", &mut || validate(&req, 4096).expect("valid"));
        cell("preprocess", &mut || {
            std::hint::black_box(batched.preprocess(&req));
        });
        let prepared = batched.preprocess(&req);
        let mut outputs: Vec<Vec<f32>> = vec![Vec::new(); sessions.parts.len()];
        cell("inference (1 thread, every part)", &mut || {
            for ((s, rows), out) in sessions
                .parts
                .iter_mut()
                .zip(prepared.part_rows())
                .zip(outputs.iter_mut())
            {
                out.clear();
                s.run_chunked(&rows.features, rows.rows, defaults.max_batch, out, |_| {})
                    .expect("inference");
            }
        });
        cell("postprocess", &mut || {
            std::hint::black_box(
                batched
                    .postprocess(&req, &prepared, &outputs)
                    .expect("post"),
            );
        });
        cell("complete (server default)", &mut || {
            batched.complete_blocking(&req).expect("complete");
        });
        cell("complete via inference thread", &mut || {
            queued.complete_blocking(&req).expect("complete");
        });
        cell(
            "JSON body to JSON body (decode, complete, encode)",
            &mut || {
                let req: CompleteRequest = parse_json(&body).expect("request");
                let answer = batched.complete_blocking(&req).expect("complete");
                std::hint::black_box(serde_json::to_vec(&answer).expect("answer"));
            },
        );
        if gap != Gap::None {
            // a hot loop keeps itself warm: the keeper only acts in the gaps. Its core exists
            // only for this cell, so that its keeper's runs take no CPU from the others.
            let kept_warm = core(&model_dir, kept_warm_config.clone());
            cell(&warm_stage, &mut || {
                kept_warm.complete_blocking(&req).expect("complete");
            });
        }
    }

    println!();
    println!(
        "| {:<50} | {:>5} | {:>11} | {:>12} | {:>12} | {:>11} | {:>11} | {:>12} |",
        "stage",
        "batch",
        "before each",
        "call p50 µs",
        "call p99 µs",
        "pose p50 µs",
        "pose p99 µs",
        "poses/s p50"
    );
    println!(
        "|{:-<52}|{:->7}|{:->13}|{:->14}|{:->14}|{:->13}|{:->13}|{:->14}|",
        "", "", "", "", "", "", "", ""
    );
    let mut rows = Vec::new();
    for c in &cells {
        let (p50, p99) = (c.quantile(0.5), c.quantile(0.99));
        let us = |d: Duration| d.as_secs_f64() * 1e6;
        let rate = c.batch as f64 / p50.as_secs_f64();
        println!(
            "| {:<50} | {:>5} | {:>11} | {:>12.2} | {:>12.2} | {:>11.3} | {:>11.3} | {:>12.0} |",
            c.stage,
            c.batch,
            c.gap.label(),
            us(p50),
            us(p99),
            us(p50) / c.batch as f64,
            us(p99) / c.batch as f64,
            rate
        );
        rows.push(json!({
            "stage": c.stage, "batch": c.batch, "iterations": c.times.len(),
            "gap": match c.gap { Gap::None => "none", Gap::Sleep => "sleep", Gap::Spin => "spin" },
            "call_p50_us": us(p50), "call_p99_us": us(p99),
            "pose_p50_us": us(p50) / c.batch as f64, "pose_p99_us": us(p99) / c.batch as f64,
            "poses_per_s_p50": rate,
        }));
    }
    let cell = |stage: &str, batch: usize, gap: Gap| {
        cells
            .iter()
            .find(|c| c.stage == stage && c.batch == batch && c.gap == gap)
    };
    let find = |stage: &str, batch: usize| cell(stage, batch, Gap::None).map(|c| c.quantile(0.5));
    let paper = model_dir.ends_with("sdr-gain-paper");
    println!();
    if let Some(d) = find("complete (server default)", 1) {
        let us = d.as_secs_f64() * 1e6;
        // the paper model (the "today's model") is held to 10 µs, a whole-pose model
        // to the default model's serving budget
        let want = if paper { 10.0 } else { 20.0 };
        println!(
            "target: completion of 1 pose ≤ {want} µs median: {us:.1} µs ({})",
            verdict(us <= want)
        );
    }
    let stage = "complete (server default)";
    if let (Some(hot), Some(idle), Some(spun)) = (
        cell(stage, 1, Gap::None),
        cell(stage, 1, Gap::Sleep),
        cell(stage, 1, Gap::Spin),
    ) {
        let hot50 = hot.quantile(0.5).as_secs_f64() * 1e6;
        let (idle50, idle99) = (
            idle.quantile(0.5).as_secs_f64() * 1e6,
            idle.quantile(0.99).as_secs_f64() * 1e6,
        );
        println!(
            "target: 1 pose after {} ms idle, p50 ≤ 1.3 × the hot loop's p50 ({hot50:.1} µs): \
             {idle50:.1} µs = {:.2} × ({})",
            IDLE_GAP.as_millis(),
            idle50 / hot50,
            verdict(idle50 <= 1.3 * hot50)
        );
        println!(
            "target: 1 pose after {} ms idle, p99 ≤ 2 × the hot loop's p50: {idle99:.1} µs = \
             {:.2} × ({})",
            IDLE_GAP.as_millis(),
            idle99 / hot50,
            verdict(idle99 <= 2.0 * hot50)
        );
        let spun50 = spun.quantile(0.5).as_secs_f64() * 1e6;
        println!(
            "  (after {} ms spinning instead: p50 {spun50:.1} µs = {:.2} × the hot loop's)",
            IDLE_GAP.as_millis(),
            spun50 / hot50
        );
        if let Some(warm) = cell(&warm_stage, 1, Gap::Sleep) {
            let (w50, w99) = (
                warm.quantile(0.5).as_secs_f64() * 1e6,
                warm.quantile(0.99).as_secs_f64() * 1e6,
            );
            println!(
                "  with --keep-warm-us {}: after {} ms idle p50 {w50:.1} µs = {:.2} ×, p99 \
                 {w99:.1} µs = {:.2} × the hot loop's p50",
                keep_warm.as_micros(),
                IDLE_GAP.as_millis(),
                w50 / hot50,
                w99 / hot50
            );
        }
    }
    if let Some(d) = find("inference (1 thread, every part)", 512) {
        // The serving budgets: a whole-pose model ≥ 250 k poses/s; the paper model's small
        // generators ≥ 1 M.
        let want = if paper { 1e6 } else { 2.5e5 };
        let rate = 512.0 / d.as_secs_f64();
        println!(
            "target: one inference thread at 512 poses a batch ≥ {want:.0} poses/s: {rate:.0} ({})",
            verdict(rate >= want)
        );
    }
    let report = json!({
        "benchmark": "pipeline",
        "model": batched.info().id.as_ref(),
        "ort": model.ort_build_info,
        "settings": {"intra_op_threads": 1, "inference_threads": defaults.threads,
                     "max_batch": defaults.max_batch, "inline_max_poses": defaults.inline_max_poses,
                     "cpus": cpus, "budget_ms_per_cell": budget.as_millis() as u64,
                     "idle_gap_ms": IDLE_GAP.as_secs_f64() * 1e3, "idle_iterations": idle_iters,
                     "keep_warm_us": keep_warm.as_micros() as u64},
        "cells": rows,
    });
    if let Some(dir) = json_path.parent() {
        std::fs::create_dir_all(dir).expect("result folder");
    }
    std::fs::write(
        &json_path,
        serde_json::to_string_pretty(&report).expect("json") + "\n",
    )
    .unwrap_or_else(|e| panic!("cannot write {}: {e}", json_path.display()));
    println!("wrote {}", json_path.display());
}

fn verdict(met: bool) -> &'static str {
    if met { "met" } else { "MISSED" }
}
