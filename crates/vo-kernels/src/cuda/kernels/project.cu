// vo's CUDA kernels: the fused projection, its gradient and the validity mask (MIN_DEPTH, TOL, BLOCK come from the Rust side). Compiled at run time with NVRTC (cuda/mod.rs); see
// cuda/project.rs for what each kernel computes and why. Issue 23.
typedef long long i64;

// Pixel (u, v) of batch item b at depth d: ray = K^-1 (u, v, 1), X = d ray, cam = P[:, :3] X + P[:, 3].
__device__ void point(const float* pk, double u, double v, double d, double r[3], double x[3],
                      double cam[3]) {
    double p[12], k[9];
    for (int i = 0; i < 12; ++i) p[i] = (double)pk[i];
    for (int i = 0; i < 9; ++i) k[i] = (double)pk[12 + i];
    r[0] = k[0] * u + k[1] * v + k[2];
    r[1] = k[3] * u + k[4] * v + k[5];
    r[2] = k[6] * u + k[7] * v + k[8];
    for (int i = 0; i < 3; ++i) x[i] = d * r[i];
    for (int i = 0; i < 3; ++i)
        cam[i] = p[4 * i] * x[0] + p[4 * i + 1] * x[1] + p[4 * i + 2] * x[2] + p[4 * i + 3];
}

// depth [B,1,H,W], pk [B,21] -> coords [B,H,W,2].
extern "C" __global__ void vo_project_fwd(const float* depth, const float* pk, float* out,
                                          int b, int h, int w) {
    i64 k = (i64)blockIdx.x * blockDim.x + threadIdx.x;
    i64 n = (i64)h * w;
    if (k >= (i64)b * n) return;
    i64 bi = k / n, pix = k % n;
    double r[3], x[3], cam[3];
    point(pk + 21 * bi, (double)(pix % w), (double)(pix / w), (double)depth[k], r, x, cam);
    double z = fmax(cam[2], MIN_DEPTH);
    out[2 * k] = (float)(cam[0] / z);
    out[2 * k + 1] = (float)(cam[1] / z);
}

// Gradients: depth part written per pixel into gd; each block's sum of the 12 proj shares into
// partial[(bi * nblk + blockIdx.x) * 12 + j]. Grid (nblk, B), BLOCK threads.
extern "C" __global__ void vo_project_bwd(const float* depth, const float* pk, const float* grad,
                                          float* gd, double* partial, int h, int w) {
    __shared__ double sh[BLOCK];
    i64 n = (i64)h * w;
    i64 bi = blockIdx.y, pix = (i64)blockIdx.x * BLOCK + threadIdx.x;
    double gp[12];
    for (int j = 0; j < 12; ++j) gp[j] = 0.0;
    if (pix < n) {
        i64 k = bi * n + pix;
        double r[3], x[3], cam[3];
        const float* pkb = pk + 21 * bi;
        point(pkb, (double)(pix % w), (double)(pix / w), (double)depth[k], r, x, cam);
        bool clamped = cam[2] < MIN_DEPTH;
        double z = clamped ? MIN_DEPTH : cam[2];
        double gx = (double)grad[2 * k], gy = (double)grad[2 * k + 1];
        double gc[3] = {gx / z, gy / z, clamped ? 0.0 : -(gx * cam[0] + gy * cam[1]) / (z * z)};
        double gxv[3] = {0.0, 0.0, 0.0};
        for (int i = 0; i < 3; ++i) {
            for (int j = 0; j < 3; ++j) {
                gp[4 * i + j] += gc[i] * x[j];
                gxv[j] += (double)pkb[4 * i + j] * gc[i];
            }
            gp[4 * i + 3] += gc[i];
        }
        gd[k] = (float)(gxv[0] * r[0] + gxv[1] * r[1] + gxv[2] * r[2]);
    }
    for (int j = 0; j < 12; ++j) {
        sh[threadIdx.x] = gp[j];
        __syncthreads();
        for (int s = BLOCK / 2; s > 0; s >>= 1) {
            if (threadIdx.x < s) sh[threadIdx.x] += sh[threadIdx.x + s];
            __syncthreads();
        }
        if (threadIdx.x == 0) partial[(bi * gridDim.x + blockIdx.x) * 12 + j] = sh[0];
        __syncthreads();
    }
}

// One thread per (b, j of 21): the proj gradient (block partials added in order), 0 for K^-1.
extern "C" __global__ void vo_project_bwd_sum(const double* partial, float* gpk, int b, int nblk) {
    int t = blockIdx.x * blockDim.x + threadIdx.x;
    if (t >= b * 21) return;
    int bi = t / 21, j = t % 21;
    double s = 0.0;
    if (j < 12) {
        for (int k = 0; k < nblk; ++k) s += partial[((i64)bi * nblk + k) * 12 + j];
    }
    gpk[t] = (float)s;
}

// coords [B,Ho,Wo,2] -> [B,1,Ho,Wo]: 1 inside [0, W-1] x [0, H-1] within TOL, else 0.
extern "C" __global__ void vo_validity(const float* coords, float* out, unsigned long long n,
                                       double xmax, double ymax) {
    unsigned long long i = (unsigned long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= n) return;
    double x = (double)coords[2 * i], y = (double)coords[2 * i + 1];
    out[i] = (x >= -TOL && x <= xmax && y >= -TOL && y <= ymax) ? 1.0f : 0.0f;
}
