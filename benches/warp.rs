//! Rust benchmark harness (`cargo bench --bench warp [-- --quick] [-- --json PATH]`), no framework:
//! the single-sample time distribution, batch throughput with 1 and all threads, and precomputation
//! (projection + warp build) with its growth in H*W and in order. Prints medians over repeated runs;
//! `--json PATH` writes them for `benchmarks/bench.py`, which merges them into one table.
//! `--quick` shrinks every size so that CI only checks that it runs.

use sh_sampling::kernels::{tree, Isa};
use sh_sampling::projection::project_latlong;
use sh_sampling::{Method, ShWarp};
use std::hint::black_box;
use std::time::Instant;

/// A deterministic map with a few soft lights over a dim gradient (the shape of `scenes/main.xml`'s
/// studio map), `h x w` luminance.
fn studio(h: usize, w: usize) -> Vec<f64> {
    let lights = [([0.3f64, 0.8, 0.5], 0.25, 40.0), ([-0.7, 0.5, -0.3], 0.15, 80.0), ([0.1, 0.2, -0.97], 0.4, 10.0)];
    let mut img = vec![0.0; h * w];
    for i in 0..h {
        let theta = (i as f64 + 0.5) / h as f64 * std::f64::consts::PI;
        for j in 0..w {
            let phi = (j as f64 + 0.5) / w as f64 * 2.0 * std::f64::consts::PI;
            let d = [phi.sin() * theta.sin(), theta.cos(), -phi.cos() * theta.sin()];
            let mut v = 0.05 + 0.1 * d[1].max(0.0);
            for (c, r, l) in lights {
                let n = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
                let cos = (d[0] * c[0] + d[1] * c[1] + d[2] * c[2]) / n;
                let ang = cos.clamp(-1.0, 1.0).acos();
                v += l * (-(ang / r).powi(2)).exp();
            }
            img[i * w + j] = v;
        }
    }
    img
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// xorshift64*: cheap, deterministic uniform numbers in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545F4914F6CDD1D) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}

fn time<F: FnMut()>(mut f: F) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64()
}

/// Least-squares slope of log(t) against log(x).
fn exponent(x: &[f64], t: &[f64]) -> f64 {
    let lx: Vec<f64> = x.iter().map(|v| v.ln()).collect();
    let lt: Vec<f64> = t.iter().map(|v| v.ln()).collect();
    let n = x.len() as f64;
    let (mx, mt) = (lx.iter().sum::<f64>() / n, lt.iter().sum::<f64>() / n);
    let cov: f64 = lx.iter().zip(&lt).map(|(a, b)| (a - mx) * (b - mt)).sum();
    let var: f64 = lx.iter().map(|a| (a - mx).powi(2)).sum();
    cov / var
}

/// Peak resident set of this process so far (VmHWM), in MiB.
fn peak_rss_mib() -> f64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    let json_path = args.iter().position(|a| a == "--json").and_then(|i| args.get(i + 1)).cloned();
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let mut results: Vec<(String, f64, String)> = Vec::new();
    let mut put = |name: &str, value: f64, unit: &str| {
        println!("{name:<44} {value:>12.4} {unit}");
        results.push((name.to_string(), value, unit.to_string()));
    };

    // The warp of the benchmark: studio map 256x512, order 24, depth 8, epsilon 0.01.
    let (h, w) = (256, 512);
    let coeffs = project_latlong(&studio(h, w), h, w, 24);
    let warp = ShWarp::new(&coeffs, 8, 0.01, Method::Robust).unwrap();
    let mut rng = Rng(0x9E3779B97F4A7C15);

    let only = std::env::var("BENCH_ONLY").unwrap_or_default();
    // -- precomputation first, so that the peak RSS is its own --------------------------------------
    let depth = if quick { 6 } else { 10 };
    let order = if quick { 8 } else { 32 };
    if only.is_empty() || only == "precompute" {
    // -- precomputation: 2048x1024 at order 32, warp at depth 10 -----------------------------------
    let (ph, pw) = if quick { (128, 256) } else { (1024, 2048) };
    let map = studio(ph, pw);
    let rss0 = peak_rss_mib();
    let mut tp = Vec::new();
    let mut tw = Vec::new();
    for _ in 0..(if quick { 1 } else { 5 }) {
        let mut c = Vec::new();
        tp.push(time(|| c = project_latlong(&map, ph, pw, order)));
        tw.push(time(|| {
            black_box(ShWarp::new(&c, depth, 0.01, Method::Robust).unwrap());
        }));
    }
    let mut tt: Vec<f64> = tp.iter().zip(&tw).map(|(a, b)| a + b).collect();
    put(&format!("precompute {pw}x{ph} order {order} + warp depth {depth}"), median(&mut tt), "s");
    put("  of which projection", median(&mut tp), "s");
    put("  of which warp build", median(&mut tw), "s");
    put("peak RSS (VmHWM) after precomputation", peak_rss_mib(), "MiB");
    put("  peak RSS before it (map and warp of the other benchmarks)", rss0, "MiB");
    drop(map);
    }
    if only.is_empty() || only == "single" {
    // -- single sample: independent samples on one thread, and a dependent chain (latency) ---------
    let block = if quick { 100 } else { 1000 };
    let blocks = if quick { 50 } else { 3000 };
    // Fresh u for every block (a pool of `blocks * block` of them): repeating a few thousand u lets the
    // branch predictor learn their paths, which flatters the figure by about 40 %.
    let pool: Vec<[f64; 2]> = (0..blocks * block).map(|_| [rng.next(), rng.next()]).collect();
    let us = &pool[..block];
    for u in us {
        black_box(warp.sample(black_box(*u)));
    }
    let mut per: Vec<f64> = pool
        .chunks(block)
        .map(|us| {
            time(|| {
                for u in us {
                    black_box(warp.sample(black_box(*u)));
                }
            }) * 1e9
                / block as f64
        })
        .collect();
    per.sort_by(|a, b| a.partial_cmp(b).unwrap());
    for (label, p) in [("min", 0.0), ("p10", 0.1), ("median", 0.5), ("p90", 0.9), ("p99", 0.99)] {
        put(&format!("single sample, depth 8 [{label}]"), percentile(&per, p), "ns");
    }
    // Dependent chain: the next u is taken from the last direction, so samples cannot overlap.
    let mut lat: Vec<f64> = (0..blocks)
        .map(|b| {
            let mut u = us[b % block];
            time(|| {
                for _ in 0..block {
                    let (d, p) = warp.sample(u);
                    u = [(d[0] * 0.5 + 0.5).min(0.999), (d[2] * 0.5 + 0.5 + p * 1e-9).min(0.999)];
                }
            }) * 1e9
                / block as f64
        })
        .collect();
    black_box(&lat);
    lat.sort_by(|a, b| a.partial_cmp(b).unwrap());
    put("single sample latency (dependent) [median]", percentile(&lat, 0.5), "ns");
    put("single sample latency (dependent) [p99]", percentile(&lat, 0.99), "ns");
    let mut pdf_per: Vec<f64> = {
        let ds: Vec<[f64; 3]> = pool.iter().map(|u| warp.sample(*u).0).collect();
        (0..blocks)
            .map(|_| {
                time(|| {
                    for d in &ds[..block] {
                        black_box(warp.pdf(black_box(*d)));
                    }
                }) * 1e9
                    / block as f64
            })
            .collect()
    };
    put("single pdf, depth 8 [median]", median(&mut pdf_per), "ns");
    // The same through the one-lane kernel (f32 walk, polynomial sine and cosine): the single sample of
    // the scalar variants and of one-row calls.
    let mut per: Vec<f64> = pool
        .chunks(block)
        .map(|us| {
            time(|| {
                for u in us {
                    black_box(sh_sampling::kernels::tree::sample_one(&warp, black_box(*u)));
                }
            }) * 1e9
                / block as f64
        })
        .collect();
    per.sort_by(|a, b| a.partial_cmp(b).unwrap());
    for (label, p) in [("min", 0.0), ("median", 0.5), ("p99", 0.99)] {
        put(&format!("single sample (kernel), depth 8 [{label}]"), percentile(&per, p), "ns");
    }

    }
    if only.is_empty() || only == "batch" {
    // -- batches: 4M samples, with 1 and all threads ------------------------------------------------
    let n = if quick { 1 << 16 } else { 1 << 22 };
    let reps = if quick { 2 } else { 9 };
    let u: Vec<f64> = (0..2 * n).map(|_| rng.next()).collect();
    let mut dirs = vec![0.0; 3 * n];
    let mut pdf = vec![0.0; n];
    let mut tcounts = vec![1];
    if threads > 1 {
        tcounts.push(threads);
    }
    {
        // The same walk on one 16K chunk over and over: tables and buffers stay in cache. Against the
        // 4M rows below it shows what streaming the batch through memory costs.
        let m = 1 << 14;
        let (mut d, mut p) = (vec![0.0; 3 * m], vec![0.0; m]);
        warp.sample_chunk(&u[..2 * m], &mut d, &mut p);
        let mut ts: Vec<f64> = (0..reps * 20).map(|_| time(|| warp.sample_chunk(&u[..2 * m], &mut d, &mut p))).collect();
        put("sample_chunk 16K in cache, 1 thread", m as f64 / median(&mut ts) / 1e6, "M/s");
    }
    for &t in &tcounts {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap();
        pool.install(|| {
            warp.sample_batch(&u, &mut dirs, &mut pdf);
            let mut ts: Vec<f64> = (0..reps).map(|_| time(|| warp.sample_batch(&u, &mut dirs, &mut pdf))).collect();
            put(&format!("sample_batch 4M, {t} thread(s)"), n as f64 / median(&mut ts) / 1e6, "M/s");
            let mut ts: Vec<f64> = (0..reps).map(|_| time(|| warp.pdf_batch(&dirs, &mut pdf))).collect();
            put(&format!("pdf_batch 4M, {t} thread(s)"), n as f64 / median(&mut ts) / 1e6, "M/s");
            for isa in [Isa::Portable, Isa::best()] {
                if isa == Isa::Portable && Isa::best() == Isa::Portable && t > 1 {
                    continue;
                }
                let name = isa.name();
                let mut ts: Vec<f64> = (0..reps).map(|_| time(|| tree::sample_batch(&warp, isa, &u, &mut dirs, &mut pdf))).collect();
                put(&format!("kernel {name} sample_batch 4M, {t} thread(s)"), n as f64 / median(&mut ts) / 1e6, "M/s");
                let mut ts: Vec<f64> = (0..reps).map(|_| time(|| { tree::pdf_batch(&warp, isa, &dirs, &mut pdf); })).collect();
                put(&format!("kernel {name} pdf_batch 4M, {t} thread(s)"), n as f64 / median(&mut ts) / 1e6, "M/s");
            }
        });
    }
    drop((u, dirs, pdf));
    }
    if !(only.is_empty() || only == "precompute") {
        return;
    }


    // Growth with H*W (order fixed) and with order (map fixed): measured exponents.
    let sizes: &[(usize, usize)] = if quick { &[(32, 64), (64, 128)] } else { &[(256, 512), (512, 1024), (1024, 2048)] };
    let mut xs = Vec::new();
    let mut ts = Vec::new();
    for &(sh, sw) in sizes {
        let m = studio(sh, sw);
        let mut t: Vec<f64> = (0..3).map(|_| time(|| { black_box(project_latlong(&m, sh, sw, order)); })).collect();
        xs.push((sh * sw) as f64);
        ts.push(median(&mut t));
    }
    put(&format!("projection time ~ (H*W)^a at order {order}: a"), exponent(&xs, &ts), "");
    let orders: &[usize] = if quick { &[4, 8] } else { &[16, 32, 64] };
    let (oh, ow) = if quick { (64, 128) } else { (512, 1024) };
    let m = studio(oh, ow);
    let (mut xs, mut tp, mut tw) = (Vec::new(), Vec::new(), Vec::new());
    for &o in orders {
        let mut t: Vec<f64> = (0..3).map(|_| time(|| { black_box(project_latlong(&m, oh, ow, o)); })).collect();
        let c = project_latlong(&m, oh, ow, o);
        let mut u: Vec<f64> = (0..3).map(|_| time(|| { black_box(ShWarp::new(&c, depth, 0.01, Method::Robust).unwrap()); })).collect();
        xs.push(o as f64);
        tp.push(median(&mut t));
        tw.push(median(&mut u));
    }
    put(&format!("projection time ~ order^b ({ow}x{oh}): b"), exponent(&xs, &tp), "");
    put(&format!("warp build time ~ order^c (depth {depth}): c"), exponent(&xs, &tw), "");

    if let Some(path) = json_path {
        let body: Vec<String> = results
            .iter()
            .map(|(k, v, u)| format!("  {{\"name\": {k:?}, \"value\": {v:e}, \"unit\": {u:?}}}"))
            .collect();
        let text = format!("{{\"threads\": {threads}, \"quick\": {quick}, \"results\": [\n{}\n]}}\n", body.join(",\n"));
        std::fs::write(&path, text).expect("cannot write the --json file");
    }
}
