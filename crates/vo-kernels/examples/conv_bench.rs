//! Times stock candle conv2d / conv_transpose2d against `vo_kernels::conv` on DispNet and
//! mask-decoder layer shapes at 128×416, batch 4 (f32, CPU). Run with RAYON_NUM_THREADS=2:
//! `cargo run --release -p vo-kernels --example conv_bench [reps]`.

use candle_core::{Device, Result, Tensor, Var};
use std::time::Instant;
use vo_kernels::conv;

// The training binary runs under mimalloc; so does this timing.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// One layer to time: conv (`cout` from `[b, cin, h, w]`) or transposed conv.
struct Case {
    name: &'static str,
    input: [usize; 4],
    cout: usize,
    k: usize,
    stride: usize,
    padding: usize,
    /// `Some(output_padding)` for a transposed conv.
    transpose: Option<usize>,
}

/// Median times of one case in ms: stock and fast forward, stock and fast forward + backward.
#[derive(Clone, Copy, Default)]
struct Medians {
    stock_fw: f64,
    fast_fw: f64,
    stock_fb: f64,
    fast_fb: f64,
}

/// A 64-bit LCG for the benchmark's inputs (their values do not matter, only their sizes).
struct Lcg(u64);

impl Lcg {
    /// Uniform in [−1, 1).
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

fn rand(rng: &mut Lcg, dims: &[usize], dev: &Device) -> Result<Tensor> {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.next()).collect();
    Tensor::from_vec(v, dims, dev)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The layers timed: the paper preset's most expensive DispNet and mask-decoder shapes.
fn cases() -> Vec<Case> {
    vec![
        Case {
            name: "conv 7x7 s2 p3 (4,3,128,416)->32",
            input: [4, 3, 128, 416],
            cout: 32,
            k: 7,
            stride: 2,
            padding: 3,
            transpose: None,
        },
        Case {
            name: "conv 7x7 s1 p3 (4,32,64,208)->32",
            input: [4, 32, 64, 208],
            cout: 32,
            k: 7,
            stride: 1,
            padding: 3,
            transpose: None,
        },
        Case {
            name: "conv 3x3 s1 p1 (4,32,64,208)->64",
            input: [4, 32, 64, 208],
            cout: 64,
            k: 3,
            stride: 1,
            padding: 1,
            transpose: None,
        },
        Case {
            name: "conv 3x3 s2 p1 (4,128,32,104)->256",
            input: [4, 128, 32, 104],
            cout: 256,
            k: 3,
            stride: 2,
            padding: 1,
            transpose: None,
        },
        Case {
            name: "conv 3x3 s1 p1 (4,512,8,26)->512",
            input: [4, 512, 8, 26],
            cout: 512,
            k: 3,
            stride: 1,
            padding: 1,
            transpose: None,
        },
        Case {
            name: "conv 3x3 s1 p1 (4,17,128,416)->16",
            input: [4, 17, 128, 416],
            cout: 16,
            k: 3,
            stride: 1,
            padding: 1,
            transpose: None,
        },
        Case {
            name: "deconv 3x3 s2 p1 op1 (4,64,32,104)->32",
            input: [4, 64, 32, 104],
            cout: 32,
            k: 3,
            stride: 2,
            padding: 1,
            transpose: Some(1),
        },
        Case {
            name: "deconv 4x4 s2 p1 (4,32,64,208)->16",
            input: [4, 32, 64, 208],
            cout: 16,
            k: 4,
            stride: 2,
            padding: 1,
            transpose: Some(0),
        },
    ]
}

/// Times `c` `reps` times (after one warm-up of each), stock and fast interleaved so that load
/// changes hit both alike.
fn time_case(c: &Case, rng: &mut Lcg, reps: usize, dev: &Device) -> Result<Medians> {
    let cin = c.input[1];
    let w_dims = match c.transpose {
        None => [c.cout, cin, c.k, c.k],
        Some(_) => [cin, c.cout, c.k, c.k],
    };
    let x = Var::from_tensor(&rand(rng, &c.input, dev)?)?;
    let w = Var::from_tensor(&rand(rng, &w_dims, dev)?)?;
    let bias = Var::from_tensor(&rand(rng, &[c.cout], dev)?)?;
    let stock = |x: &Tensor, w: &Tensor, bias: &Tensor| -> Result<Tensor> {
        let out = match c.transpose {
            None => x.conv2d(w, c.padding, c.stride, 1, 1)?,
            Some(op) => x.conv_transpose2d(w, c.padding, op, c.stride, 1)?,
        };
        out.broadcast_add(&bias.reshape((1, c.cout, 1, 1))?)
    };
    let fast = |x: &Tensor, w: &Tensor, bias: &Tensor| -> Result<Tensor> {
        match c.transpose {
            None => conv::conv2d(x, w, Some(bias), c.stride, c.padding),
            Some(op) => conv::conv_transpose2d(x, w, Some(bias), c.stride, c.padding, op),
        }
    };
    let out_dims = fast(&x, &w, &bias)?.dims().to_vec();
    assert_eq!(out_dims, stock(&x, &w, &bias)?.dims());
    let r = rand(rng, &out_dims, dev)?;
    let fw = |f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>| -> Result<f64> {
        let t = Instant::now();
        let out = f(x.as_tensor(), w.as_tensor(), bias.as_tensor())?;
        drop(out);
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    let fb = |f: &dyn Fn(&Tensor, &Tensor, &Tensor) -> Result<Tensor>| -> Result<f64> {
        let t = Instant::now();
        let out = f(x.as_tensor(), w.as_tensor(), bias.as_tensor())?;
        let grads = (out * &r)?.sum_all()?.backward()?;
        drop(grads);
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    fw(&stock)?;
    fw(&fast)?;
    let (mut sf, mut ff, mut sb, mut fbv) = (vec![], vec![], vec![], vec![]);
    for _ in 0..reps {
        sf.push(fw(&stock)?);
        ff.push(fw(&fast)?);
        sb.push(fb(&stock)?);
        fbv.push(fb(&fast)?);
    }
    Ok(Medians {
        stock_fw: median(sf),
        fast_fw: median(ff),
        stock_fb: median(sb),
        fast_fb: median(fbv),
    })
}

/// The thread count and the table's header.
fn print_header(reps: usize) {
    println!(
        "threads: {} (RAYON_NUM_THREADS={}), reps {reps}, times are medians in ms",
        rayon::current_num_threads(),
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into())
    );
    println!(
        "{:<40} {:>9} {:>9} {:>6} | {:>9} {:>9} {:>6}",
        "layer", "stock fw", "fast fw", "ratio", "stock fb", "fast fb", "ratio"
    );
}

/// One row of the table.
fn print_row(name: &str, m: &Medians) {
    let Medians {
        stock_fw: sf,
        fast_fw: ff,
        stock_fb: sb,
        fast_fb: fbm,
    } = *m;
    println!(
        "{:<40} {sf:>9.1} {ff:>9.1} {:>6.2} | {sb:>9.1} {fbm:>9.1} {:>6.2}",
        name,
        ff / sf,
        fbm / sb
    );
}

fn main() -> Result<()> {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let dev = Device::Cpu;
    print_header(reps);
    let mut rng = Lcg(8);
    let mut total = Medians::default();
    for c in &cases() {
        let m = time_case(c, &mut rng, reps, &dev)?;
        total.stock_fw += m.stock_fw;
        total.fast_fw += m.fast_fw;
        total.stock_fb += m.stock_fb;
        total.fast_fb += m.fast_fb;
        print_row(c.name, &m);
    }
    print_row("sum of medians", &total);
    Ok(())
}
