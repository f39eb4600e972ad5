// vo's CUDA kernels: the bilinear sampler and its two gradients. Compiled at run time with NVRTC (cuda/mod.rs); see
// cuda/sampler.rs for what each kernel computes and why. Issue 23.
typedef long long i64;

__device__ bool finite_d(double v) {
    return (__double_as_longlong(v) & 0x7ff0000000000000LL) != 0x7ff0000000000000LL;
}

// The four neighbours (x0,y0), (x0+1,y0), (x0,y0+1), (x0+1,y0+1): flat index or -1 outside,
// and the bilinear weights. False for a non-finite point (it reads nothing).
struct Taps { i64 idx[4]; double w[4]; double a; double b; };

__device__ bool taps(double x, double y, int h, int w, int border, Taps* t) {
    if (!finite_d(x) || !finite_d(y)) return false;
    double x0 = floor(x), y0 = floor(y);
    double a = x - x0, b = y - y0;
    t->a = a; t->b = b;
    // Rust's saturating float-to-int cast, within a range where +1 cannot overflow.
    i64 xi = (i64)fmin(fmax(x0, -4.0e18), 4.0e18);
    i64 yi = (i64)fmin(fmax(y0, -4.0e18), 4.0e18);
    bool clampit = border && h > 0 && w > 0;
    for (int j = 0; j < 4; ++j) {
        i64 u = xi + (j & 1), v = yi + (j >> 1);
        if (clampit) {
            u = u < 0 ? 0 : (u > w - 1 ? w - 1 : u);
            v = v < 0 ? 0 : (v > h - 1 ? h - 1 : v);
        }
        t->idx[j] = (u >= 0 && v >= 0 && u < w && v < h) ? v * w + u : -1;
    }
    t->w[0] = (1.0 - a) * (1.0 - b);
    t->w[1] = a * (1.0 - b);
    t->w[2] = (1.0 - a) * b;
    t->w[3] = a * b;
    return true;
}

// img [B,C,Hi,Wi], coords [B,Ho,Wo,2] -> out [B,C,Ho,Wo]; one thread per (b, output pixel).
extern "C" __global__ void vo_sample_fwd(const float* img, const float* coords, float* out,
                                         int b, int c, int hi, int wi, int npix, int border) {
    i64 k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * npix) return;
    i64 bi = k / npix, p = k % npix;
    Taps t;
    bool ok = taps((double)coords[2 * k], (double)coords[2 * k + 1], hi, wi, border, &t);
    for (int ci = 0; ci < c; ++ci) {
        const float* plane = img + (bi * c + ci) * (i64)hi * wi;
        double acc = 0.0;
        if (ok) {
            for (int j = 0; j < 4; ++j) {
                if (t.idx[j] >= 0) acc += t.w[j] * (double)plane[t.idx[j]];
            }
        }
        out[(bi * c + ci) * (i64)npix + p] = (float)acc;
    }
}

// grad [B,C,Ho,Wo], coords -> acc [B,C,Hi,Wi] (f64, zeroed), scattered with atomicAdd.
extern "C" __global__ void vo_sample_grad_image(const float* grad, const float* coords,
                                                double* acc, int b, int c, int hi, int wi,
                                                int npix, int border) {
    i64 k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * npix) return;
    i64 bi = k / npix, p = k % npix;
    Taps t;
    if (!taps((double)coords[2 * k], (double)coords[2 * k + 1], hi, wi, border, &t)) return;
    for (int ci = 0; ci < c; ++ci) {
        double gv = (double)grad[(bi * c + ci) * (i64)npix + p];
        double* plane = acc + (bi * c + ci) * (i64)hi * wi;
        for (int j = 0; j < 4; ++j) {
            if (t.idx[j] >= 0) atomicAdd(plane + t.idx[j], t.w[j] * gv);
        }
    }
}

extern "C" __global__ void vo_f64_to_f32(const double* src, float* dst, unsigned long long n) {
    unsigned long long i = (unsigned long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (i < n) dst[i] = (float)src[i];
}

// img, coords, grad [B,C,Ho,Wo] -> out [B,Ho,Wo,2]; one thread per (b, output pixel).
extern "C" __global__ void vo_sample_grad_coords(const float* img, const float* coords,
                                                 const float* grad, float* out, int b, int c,
                                                 int hi, int wi, int npix, int border) {
    i64 k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * npix) return;
    i64 bi = k / npix, p = k % npix;
    Taps t;
    double gx = 0.0, gy = 0.0;
    if (taps((double)coords[2 * k], (double)coords[2 * k + 1], hi, wi, border, &t)) {
        for (int ci = 0; ci < c; ++ci) {
            const float* plane = img + (bi * c + ci) * (i64)hi * wi;
            double g = (double)grad[(bi * c + ci) * (i64)npix + p];
            double v[4];
            for (int j = 0; j < 4; ++j) v[j] = t.idx[j] >= 0 ? (double)plane[t.idx[j]] : 0.0;
            gx += g * ((1.0 - t.b) * (v[1] - v[0]) + t.b * (v[3] - v[2]));
            gy += g * ((1.0 - t.a) * (v[2] - v[0]) + t.a * (v[3] - v[1]));
        }
    }
    out[2 * k] = (float)gx;
    out[2 * k + 1] = (float)gy;
}
