//! Times batch-1 convolutions (inference's shapes of the paper preset's deep layers) under the
//! three direct-kernel policies (measured, always, never), alternating them rep by rep so that
//! the VM's changes of speed fall on all three; prints min / median ms each.
//! `RAYON_NUM_THREADS=2 cargo run --release -p vo-kernels --example deep_bench [reps]`;
//! `COLD=1` writes 256 MiB before every call (the weights come from memory, as in a forward
//! pass of the whole network), `CASE="c1024 4x13 s1"` times one case (`s0`: the transposed
//! convs).

use candle_core::{Device, Result, Tensor};
use std::time::Instant;
use vo_kernels::conv::{self, ConvPolicy, DirectPolicy};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn rand(seed: &mut u64, dims: &[usize]) -> Result<Tensor> {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| {
            *seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((*seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
}

fn main() -> Result<()> {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20);
    // (cin, h, w, k, stride, cout); stride 0: a stride-2 transposed conv (k 3, padding 1,
    // output padding 1).
    let cases = [
        (32, 64, 208, 7, 1, 32),
        (64, 32, 104, 5, 1, 64),
        (65, 64, 208, 3, 1, 32),
        (129, 32, 104, 3, 1, 64),
        (32, 64, 208, 5, 2, 64),
        (64, 32, 104, 3, 0, 32),
        (128, 16, 52, 3, 0, 64),
        (512, 1, 4, 3, 0, 512),
        (512, 2, 7, 3, 0, 512),
        (512, 4, 13, 3, 0, 256),
        (256, 8, 26, 3, 0, 128),
        (1024, 4, 13, 3, 1, 512),
        (512, 8, 26, 3, 1, 256),
        (512, 4, 13, 3, 1, 512),
        (1024, 2, 7, 3, 1, 512),
        (256, 8, 26, 3, 1, 256),
        (256, 16, 52, 3, 1, 128),
        (128, 16, 52, 3, 1, 128),
        (512, 2, 7, 3, 1, 512),
        (256, 8, 26, 3, 2, 512),
        (512, 4, 13, 3, 2, 512),
    ];
    let cold = std::env::var_os("COLD").is_some();
    let batch: usize = std::env::var("BATCH")
        .ok()
        .and_then(|b| b.parse().ok())
        .unwrap_or(1);
    let mut flush = vec![1f32; 64 << 20];
    let mut seed = 7u64;
    let only = std::env::var("CASE").ok();
    for (cin, h, w, k, s, cout) in cases {
        if only
            .as_deref()
            .is_some_and(|o| o != format!("c{cin} {h}x{w} s{s}"))
        {
            continue;
        }
        let x = rand(&mut seed, &[batch, cin, h, w])?;
        let wt = if s == 0 {
            rand(&mut seed, &[cin, cout, k, k])?
        } else {
            rand(&mut seed, &[cout, cin, k, k])?
        };
        let b = rand(&mut seed, &[cout])?;
        let mut line = format!("c{cin} {h}x{w} k{k} s{s} m{cout}:");
        let configs = [
            ("measured", DirectPolicy::Measured),
            ("always", DirectPolicy::Always),
            ("never", DirectPolicy::Never),
        ];
        let mut t = vec![vec![]; configs.len()];
        for rep in 0..reps + 2 {
            for (c, (_, direct)) in configs.iter().enumerate() {
                let policy = ConvPolicy {
                    direct: *direct,
                    ..ConvPolicy::DEFAULT
                };
                if cold {
                    flush.iter_mut().for_each(|v| *v += 1.0);
                    std::hint::black_box(&flush);
                }
                let start = Instant::now();
                let y = if s == 0 {
                    conv::conv_transpose2d_relu_with(&policy, &x, &wt, Some(&b), 2, 1, 1)?
                } else {
                    conv::conv2d_relu_with(&policy, &x, &wt, Some(&b), s, k / 2)?
                };
                std::hint::black_box(&y);
                if rep >= 2 {
                    t[c].push(start.elapsed().as_secs_f64() * 1e3);
                }
            }
        }
        // A transposed conv's products are counted over its source pixels.
        let out = |d: usize| (d + 2 * (k / 2) - k).checked_div(s).map_or(d, |q| q + 1);
        let (ho, wo) = (out(h), out(w));
        let gf = 2.0 * (batch * cin * cout * k * k * ho * wo) as f64 / 1e9;
        for (c, (name, _)) in configs.iter().enumerate() {
            let v = &mut t[c];
            v.sort_by(|a, b| a.total_cmp(b));
            line += &format!(
                "  {name} {:.3}/{:.3} ms ({:.0} GF/s)",
                v[0],
                v[v.len() / 2],
                gf / (v[0] / 1e3)
            );
        }
        println!("{line}");
    }
    Ok(())
}
