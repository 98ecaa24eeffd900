//! Where a one-pose session run's time goes inside ONNX Runtime (issue 13): the same session
//! options as the server (graph optimisation level 3, one intra-op and one inter-op thread),
//! timed on graphs that tell the costs apart:
//! - `floor.onnx`, one `Mul` node: what any run costs (tensor wrapping, the run call, the
//!   output's allocation and extraction);
//! - the paper model's head and body, run one after the other as the server runs them, against
//!   `paper-one-graph.onnx`, the two merged into one graph (`head.*` / `body.*` tensors): what a
//!   second run costs beyond its nodes;
//! - the default model's `pose.onnx` against `pose-int8.onnx`, its weights quantized to int8
//!   (dynamic, per channel): whether its batch-1 time is its weights' memory traffic;
//! - the floor and `pose.onnx` with their inputs and outputs bound once before the calls (ORT's
//!   I/O binding): what wrapping the buffers and allocating the outputs costs in every run.
//!
//! The variant files are written by `scripts/ort_variants.py write DIR` (the trainer's
//! Python; `scripts/bench-ort` runs both and the int8 variant's accuracy check). Run:
//! `cargo bench --bench ort -- DIR [--quick]`. Cells are timed in interleaved rounds (each
//! cell once per round), so that a slow spell of the machine lands on every cell alike; the
//! table gives the median and p99 of every call, and the spread of the rounds' medians. Inputs
//! go by position, in the session's order, as the server passes them.

use std::{
    path::{Path, PathBuf},
    time::{Duration, Instant},
};

use ort::{
    memory::Allocator,
    session::{IoBinding, Session, SessionInputValue, builder::GraphOptimizationLevel},
    value::{Tensor, TensorRef, ValueType},
};
use sdr_gain::model::{Provider, locate_ort_library, ort_environment, session_builder};

/// The server's allocator (src/main.rs).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// One graph input: its name, its width, and the rows a call gives it.
struct Input {
    name: &'static str,
    width: usize,
    rows: usize,
}

/// Session options beyond the server's.
#[derive(Clone, Copy)]
enum Options {
    /// The server's.
    Server,
    /// ORT's memory pattern off.
    NoMemoryPattern,
    /// The batch axis fixed at 1 (a session for single poses).
    StaticBatch1,
    /// Graph optimisation level 1 (no fusions).
    Basic,
}

/// One session run of one file.
struct Run {
    file: &'static str,
    options: Options,
    inputs: Vec<Input>,
    /// Inputs and outputs bound once (`IoBinding`) instead of passed with every call.
    bound: bool,
}

/// What is timed: one or more session runs, one after the other.
struct Cell {
    label: &'static str,
    runs: Vec<Run>,
}

fn run(file: &'static str, inputs: &[(&'static str, usize, usize)]) -> Run {
    Run {
        file,
        options: Options::Server,
        inputs: inputs
            .iter()
            .map(|&(name, width, rows)| Input { name, width, rows })
            .collect(),
        bound: false,
    }
}

fn with(options: Options, r: Run) -> Run {
    Run { options, ..r }
}

fn bound(r: Run) -> Run {
    Run { bound: true, ..r }
}

fn plan() -> Vec<Cell> {
    // CONTRACT section 5: one `features` input, values·mask and mask (2d), then the box
    let part = |f, d: usize, rows| run(f, &[("features", 2 * d, rows)]);
    let pose = |f, rows| run(f, &[("features", 2 * 36 + 5, rows)]);
    // the same graph with the inputs and outputs of manifest schema 2 (scripts/ort_variants.py)
    let apart = |rows| {
        run(
            "pose-apart.onnx",
            &[("values", 36, rows), ("mask", 36, rows), ("box", 5, rows)],
        )
    };
    let one_graph = |head, body| {
        run(
            "paper-one-graph.onnx",
            &[("head.features", 20, head), ("body.features", 52, body)],
        )
    };
    let cell = |label, runs| Cell { label, runs };
    vec![
        cell(
            "floor: one Mul node, 1 row",
            vec![run("floor.onnx", &[("values", 10, 1), ("mask", 10, 1)])],
        ),
        cell(
            "floor, inputs and outputs pre-bound",
            vec![bound(run(
                "floor.onnx",
                &[("values", 10, 1), ("mask", 10, 1)],
            ))],
        ),
        cell("paper head alone, 1 row", vec![part("head.onnx", 10, 1)]),
        cell(
            "paper head, memory pattern off",
            vec![with(Options::NoMemoryPattern, part("head.onnx", 10, 1))],
        ),
        cell(
            "paper head, batch axis fixed at 1",
            vec![with(Options::StaticBatch1, part("head.onnx", 10, 1))],
        ),
        cell(
            "paper head, optimisation level 1",
            vec![with(Options::Basic, part("head.onnx", 10, 1))],
        ),
        cell("paper body alone, 1 row", vec![part("body.onnx", 26, 1)]),
        cell(
            "paper head + body, two runs (server)",
            vec![part("head.onnx", 10, 1), part("body.onnx", 26, 1)],
        ),
        cell("paper one graph, 1 row each part", vec![one_graph(1, 1)]),
        cell("paper one graph, head 1 row, body 0", vec![one_graph(1, 0)]),
        cell("default pose.onnx, 1 row", vec![pose("pose.onnx", 1)]),
        cell(
            "default pose.onnx, pre-bound",
            vec![bound(pose("pose.onnx", 1))],
        ),
        cell("default, inputs apart (schema 2), 1 row", vec![apart(1)]),
        cell(
            "default, inputs apart (schema 2), pre-bound",
            vec![bound(apart(1))],
        ),
        cell(
            "default pose-int8.onnx, 1 row",
            vec![pose("pose-int8.onnx", 1)],
        ),
        cell("default pose.onnx, 8 rows", vec![pose("pose.onnx", 8)]),
        cell(
            "default pose.onnx, 8 rows, pre-bound",
            vec![bound(pose("pose.onnx", 8))],
        ),
        cell("default pose.onnx, 512 rows", vec![pose("pose.onnx", 512)]),
        cell(
            "default, inputs apart (schema 2), 512 rows",
            vec![apart(512)],
        ),
        cell(
            "default pose-int8.onnx, 512 rows",
            vec![pose("pose-int8.onnx", 512)],
        ),
    ]
}

/// An input's name, shape and data.
type Feed = (&'static str, [usize; 2], Vec<f32>);

/// One loaded session run: the session, its inputs, and for a bound run the binding that
/// holds them and its preallocated outputs.
struct Prepared {
    session: Session,
    inputs: Vec<Feed>,
    binding: Option<IoBinding>,
}

/// A loaded cell: its sessions and input buffers.
struct Loaded {
    label: &'static str,
    /// Per session run, in order.
    runs: Vec<Prepared>,
    /// Rows of the first input (the table's column).
    rows: usize,
}

impl Loaded {
    fn call(&mut self) {
        for run in &mut self.runs {
            let outputs = match &run.binding {
                Some(binding) => run.session.run_binding(binding).expect("session run"),
                None => {
                    let values: Vec<SessionInputValue<'_>> = run
                        .inputs
                        .iter()
                        .map(|(_, shape, data)| {
                            TensorRef::from_array_view((*shape, &data[..]))
                                .expect("tensor")
                                .into()
                        })
                        .collect();
                    run.session.run(&values[..]).expect("session run")
                }
            };
            for (_, v) in outputs.iter() {
                let (_, data) = v.try_extract_tensor::<f32>().expect("float output");
                std::hint::black_box(data.first());
            }
        }
    }
}

/// The binding of a bound run: its inputs as owned tensors and its outputs preallocated in the
/// shapes one ordinary run gives them.
fn bind(session: &Session, inputs: &[Feed]) -> ort::Result<IoBinding> {
    // the outputs' declared shapes, their batch axis at the inputs' rows
    let rows = inputs[0].1[0];
    let shapes: Vec<(String, Vec<usize>)> = session
        .outputs()
        .iter()
        .map(|o| match o.dtype() {
            ValueType::Tensor { shape, .. } => Ok((
                o.name().to_string(),
                shape
                    .iter()
                    .map(|&d| if d < 0 { rows } else { d as usize })
                    .collect(),
            )),
            other => Err(ort::Error::new(format!(
                "output {} is not a tensor: {other:?}",
                o.name()
            ))),
        })
        .collect::<ort::Result<_>>()?;
    let mut binding = session.create_binding()?;
    for (name, shape, data) in inputs {
        binding.bind_input(*name, &Tensor::from_array((*shape, data.clone()))?)?;
    }
    for (name, dims) in shapes {
        binding.bind_output(name, Tensor::<f32>::new(&Allocator::default(), dims)?)?;
    }
    Ok(binding)
}

/// A session with the server's options (`sdr_gain::model::session_builder`, CPU, one intra-op
/// thread), changed as `options` says.
fn open(
    env: &ort::environment::Environment,
    path: &Path,
    options: Options,
) -> ort::Result<Session> {
    let builder = session_builder(env, Provider::Cpu, 1)?;
    let mut builder = match options {
        Options::Server => builder,
        Options::NoMemoryPattern => builder.with_memory_pattern(false)?,
        Options::StaticBatch1 => builder.with_dimension_override("N", 1)?,
        Options::Basic => builder.with_optimization_level(GraphOptimizationLevel::Level1)?,
    };
    builder.commit_from_file(path)
}

fn load(env: &ort::environment::Environment, dir: &Path, cell: Cell) -> Loaded {
    let rows = cell.runs[0].inputs[0].rows;
    let runs = cell
        .runs
        .into_iter()
        .map(|r| {
            let path = dir.join(r.file);
            let session =
                open(env, &path, r.options).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let mut inputs = r
                .inputs
                .into_iter()
                .map(|i| {
                    // alternate observed and hidden entries, as real inputs do; no box. A
                    // `features` row is values·mask, mask (d each), then the box (width odd)
                    let d = (i.width - if i.width.is_multiple_of(2) { 0 } else { 5 }) / 2;
                    let observed = |e: usize| e.is_multiple_of(3) as u8 as f32;
                    let data = (0..i.rows * i.width)
                        .map(|k| {
                            let e = k % i.width;
                            if i.name.ends_with("features") {
                                match e {
                                    e if e < d => 0.5 * observed(e),
                                    e if e < 2 * d => observed(e - d),
                                    _ => 0.0,
                                }
                            } else if i.name.ends_with("mask") {
                                observed(k)
                            } else if i.name == "box" {
                                0.0
                            } else {
                                0.5
                            }
                        })
                        .collect();
                    (i.name, [i.rows, i.width], data)
                })
                .collect::<Vec<Feed>>();
            // in the session's input order: the plain run passes them by position
            let order: Vec<String> = session
                .inputs()
                .iter()
                .map(|o| o.name().to_string())
                .collect();
            inputs.sort_by_key(|(name, _, _)| order.iter().position(|o| o == name));
            let binding = r.bound.then(|| {
                bind(&session, &inputs).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            });
            Prepared {
                session,
                inputs,
                binding,
            }
        })
        .collect();
    Loaded {
        label: cell.label,
        runs,
        rows,
    }
}

fn quantile(sorted: &[Duration], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e6
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let Some(dir) = args
        .iter()
        .find(|a| !a.starts_with("--"))
        .map(PathBuf::from)
    else {
        eprintln!(
            "usage: cargo bench --bench ort -- DIR [--quick]   (DIR: scripts/ort_variants.py write DIR)"
        );
        std::process::exit(2);
    };
    let library = locate_ort_library(None).expect("ONNX Runtime library (scripts/setup)");
    let (library, env) = ort_environment(&library).expect("ONNX Runtime");
    let (rounds, per_round) = if quick {
        (5, Duration::from_millis(60))
    } else {
        (15, Duration::from_millis(300))
    };
    let mut cells: Vec<Loaded> = plan().into_iter().map(|c| load(&env, &dir, c)).collect();
    let mut times: Vec<Vec<Duration>> = vec![Vec::new(); cells.len()];
    let mut round_medians: Vec<Vec<f64>> = vec![Vec::new(); cells.len()];
    for cell in &mut cells {
        for _ in 0..200 {
            cell.call();
        }
    }
    for _ in 0..rounds {
        for (i, cell) in cells.iter_mut().enumerate() {
            let mut t = Vec::new();
            let start = Instant::now();
            while start.elapsed() < per_round || t.len() < 20 {
                let s = Instant::now();
                cell.call();
                t.push(s.elapsed());
            }
            t.sort();
            round_medians[i].push(quantile(&t, 0.5));
            times[i].extend(t);
        }
    }
    println!("ONNX Runtime cost of one call (benches/ort.rs)");
    println!(
        "  ONNX Runtime {} ({}), CPU provider, optimisation level 3, 1 intra-op and 1 inter-op \
         thread, one thread calls; {rounds} interleaved rounds of {} ms per cell; files from {}",
        ort::info(),
        library.display(),
        per_round.as_millis(),
        dir.display()
    );
    println!();
    println!(
        "| what | rows | p50 µs | p99 µs | round medians µs (min–max) |\n|---|---:|---:|---:|---|"
    );
    let mut json = Vec::new();
    for ((cell, t), m) in cells.iter().zip(&mut times).zip(&mut round_medians) {
        t.sort();
        m.sort_by(f64::total_cmp);
        let (p50, p99) = (quantile(t, 0.5), quantile(t, 0.99));
        println!(
            "| {} | {} | {p50:.2} | {p99:.2} | {:.2}–{:.2} |",
            cell.label,
            cell.rows,
            m[0],
            m[m.len() - 1]
        );
        json.push(serde_json::json!({
            "what": cell.label, "rows": cell.rows, "p50_us": p50, "p99_us": p99,
            "round_median_min_us": m[0], "round_median_max_us": m[m.len() - 1],
        }));
    }
    let out = dir.join("ort.json");
    std::fs::write(
        &out,
        serde_json::to_string_pretty(&json).expect("json") + "\n",
    )
    .expect("write ort.json");
    println!("\nwrote {}", out.display());
}
