// vo's CUDA kernels: the fused masked L1 + DSSIM loss and its gradient (C1, C2, BLOCK come from the Rust side). Compiled at run time with NVRTC (cuda/mod.rs); see
// cuda/photometric.rs for what each kernel computes and why. Issue 23.
typedef long long i64;

struct Field {            // one of x, y, x², y², xy of a plane, read in f64
    const float* x; const float* y; int kind;
    __device__ double operator()(i64 q) const {
        double a = (double)x[q], b = (double)y[q];
        switch (kind) { case 0: return a; case 1: return b; case 2: return a * a;
                        case 3: return b * b; default: return a * b; }
    }
};
struct Buf {              // a plane of an f64 buffer
    const double* v;
    __device__ double operator()(i64 q) const { return v[q]; }
};

// 3x3 box sum at (i, j) with zeros outside, in the CPU's order: each row left + centre + right,
// then centre row + row above + row below.
template <class F> __device__ double box3(F f, int i, int j, int h, int w) {
    double o = 0.0;
    for (int t = 0; t < 3; ++t) {
        int r = t == 0 ? i : (t == 1 ? i - 1 : i + 1);
        if (r < 0 || r >= h) continue;
        i64 q = (i64)r * w + j;
        double left = j > 0 ? f(q - 1) : 0.0;
        double right = j + 1 < w ? f(q + 1) : 0.0;
        double s = left + f(q) + right;
        o = t == 0 ? s : o + s;
    }
    return o;
}

__device__ double inv_count(int i, int j, int h, int w) {
    int ch = (i + 1 < h - 1 ? i + 1 : h - 1) - (i > 0 ? i - 1 : 0) + 1;
    int cw = (j + 1 < w - 1 ? j + 1 : w - 1) - (j > 0 ? j - 1 : 0) + 1;
    return 1.0 / (double)(ch * cw);
}

struct Ssim { double x, y, mx, my, a, b, c, d, s; };

__device__ Ssim ssim_at(const float* xp, const float* yp, int i, int j, int h, int w) {
    double k = inv_count(i, j, h, w);
    Ssim q;
    i64 p = (i64)i * w + j;
    q.x = (double)xp[p]; q.y = (double)yp[p];
    double mxx = box3(Field{xp, yp, 2}, i, j, h, w) * k;
    double myy = box3(Field{xp, yp, 3}, i, j, h, w) * k;
    double mxy = box3(Field{xp, yp, 4}, i, j, h, w) * k;
    double mx = box3(Field{xp, yp, 0}, i, j, h, w) * k;
    double my = box3(Field{xp, yp, 1}, i, j, h, w) * k;
    double sxx = mxx - mx * mx, syy = myy - my * my, sxy = mxy - mx * my;
    q.mx = mx; q.my = my;
    q.a = 2.0 * (mx * my) + C1;
    q.b = 2.0 * sxy + C2;
    q.c = mx * mx + my * my + C1;
    q.d = sxx + syy + C2;
    q.s = (q.a * q.b) / (q.c * q.d);
    return q;
}

__device__ double clamp01(double r) { return r < 0.0 ? 0.0 : (r > 1.0 ? 1.0 : r); }

// Block-wide sum of v (BLOCK threads, fixed tree); the result is valid in thread 0.
__device__ double block_sum(double v, double* sh) {
    sh[threadIdx.x] = v;
    __syncthreads();
    for (int s = BLOCK / 2; s > 0; s >>= 1) {
        if (threadIdx.x < s) sh[threadIdx.x] += sh[threadIdx.x + s];
        __syncthreads();
    }
    double r = sh[0];
    __syncthreads();
    return r;
}

// x, y [B,C,h,w], wt [B,1,h,w] -> partial[2 * block] = (sum w|x-y|, sum w DSSIM) of its pixels.
extern "C" __global__ void vo_photo_fwd(const float* x, const float* y, const float* wt,
                                        double* partial, int b, int c, int h, int w) {
    __shared__ double sh[BLOCK];
    i64 n = (i64)h * w, k = (i64)blockIdx.x * BLOCK + threadIdx.x;
    double l1 = 0.0, ds = 0.0;
    if (k < (i64)b * c * n) {
        i64 plane = k / n, p = k % n, bi = plane / c;
        Ssim q = ssim_at(x + plane * n, y + plane * n, (int)(p / w), (int)(p % w), h, w);
        double wv = (double)wt[bi * n + p];
        l1 = wv * fabs(q.x - q.y);
        ds = wv * clamp01(q.s * -0.5 + 0.5);
    }
    double s1 = block_sum(l1, sh), s2 = block_sum(ds, sh);
    if (threadIdx.x == 0) { partial[2 * blockIdx.x] = s1; partial[2 * blockIdx.x + 1] = s2; }
}

// One block: the partials added in block order (strided per thread, then the fixed tree).
extern "C" __global__ void vo_photo_fwd_sum(const double* partial, int nblk, double nel,
                                            float* out) {
    __shared__ double sh[BLOCK];
    double l1 = 0.0, ds = 0.0;
    for (int k = threadIdx.x; k < nblk; k += BLOCK) { l1 += partial[2 * k]; ds += partial[2 * k + 1]; }
    double s1 = block_sum(l1, sh), s2 = block_sum(ds, sh);
    if (threadIdx.x == 0) { out[0] = (float)(s1 / nel); out[1] = (float)(s2 / nel); }
}

// Backward, pass 1 per (plane, pixel): g times dS/d(M x, M y², M xy) over count into gmu, gyy,
// gxy, and (with_weight) the pixel's weight-gradient share. gs = [dL/dl1, dL/ddssim].
extern "C" __global__ void vo_photo_bwd1(const float* x, const float* y, const float* wt,
                                         const float* gs, double* gmu, double* gyy, double* gxy,
                                         double* share, int b, int c, int h, int w,
                                         int with_weight, double nel) {
    i64 n = (i64)h * w, k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * c * n) return;
    i64 plane = k / n, p = k % n, bi = plane / c;
    int i = (int)(p / w), j = (int)(p % w);
    double gl = (double)gs[0], gd = (double)gs[1];
    double wv = (double)wt[bi * n + p];
    Ssim q = ssim_at(x + plane * n, y + plane * n, i, j, h, w);
    double r = q.s * -0.5 + 0.5;
    if (with_weight) share[k] = (gl * fabs(q.x - q.y) + gd * clamp01(r)) / nel;
    double slope = (r > 0.0 && r < 1.0) ? 1.0 : ((r == 0.0 || r == 1.0) ? 0.5 : 0.0);
    double g = -0.5 * gd * wv / nel * slope;
    if (g == 0.0) { gmu[k] = 0.0; gyy[k] = 0.0; gxy[k] = 0.0; return; }
    double cd = q.c * q.d;
    double ds_dmu = 2.0 * q.mx * q.b / cd - 2.0 * q.my * q.s / q.c - 2.0 * q.mx * q.a / cd
                    + 2.0 * q.my * q.s / q.d;
    double kc = inv_count(i, j, h, w);
    gmu[k] = g * ds_dmu * kc;
    gyy[k] = g * (-q.s / q.d) * kc;
    gxy[k] = g * (2.0 * q.a / cd) * kc;
}

// Pass 2 per (plane, pixel): the box sums (M's transpose) and the L1 term -> dL/dwarped.
extern "C" __global__ void vo_photo_bwd2(const float* x, const float* y, const float* wt,
                                         const float* gs, const double* gmu, const double* gyy,
                                         const double* gxy, float* out, int b, int c, int h,
                                         int w, double nel) {
    i64 n = (i64)h * w, k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * c * n) return;
    i64 plane = k / n, p = k % n, bi = plane / c;
    int i = (int)(p / w), j = (int)(p % w);
    double t_mu = box3(Buf{gmu + plane * n}, i, j, h, w);
    double t_yy = box3(Buf{gyy + plane * n}, i, j, h, w);
    double t_xy = box3(Buf{gxy + plane * n}, i, j, h, w);
    double xv = (double)x[k], yv = (double)y[k];
    double sl = (xv - yv) >= 0.0 ? 1.0 : -1.0;
    double l1 = -(double)gs[0] * (double)wt[bi * n + p] * sl / nel;
    out[k] = (float)(t_mu + 2.0 * yv * t_yy + xv * t_xy + l1);
}

// Pass 3 per (b, pixel): the weight gradient, the channels' shares added in channel order.
extern "C" __global__ void vo_photo_bwd3(const double* share, float* out, int b, int c, int h,
                                         int w) {
    i64 n = (i64)h * w, k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    if (k >= (i64)b * n) return;
    i64 bi = k / n, p = k % n;
    double s = 0.0;
    for (int ci = 0; ci < c; ++ci) s += share[(bi * c + ci) * n + p];
    out[k] = (float)s;
}
