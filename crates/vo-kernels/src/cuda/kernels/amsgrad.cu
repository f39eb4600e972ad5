// vo's CUDA kernels: the in-place AMSGrad moment and parameter updates. Compiled at run time with NVRTC (cuda/mod.rs); see
// cuda/amsgrad.rs for what each kernel computes and why. Issue 23.
// state = [m | v | v_max], n elements each.
extern "C" __global__ void vo_amsgrad_moments(float* state, const float* g, unsigned long long n,
                                              float b1, float b2, float c1, float c2) {
    unsigned long long i = (unsigned long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= n) return;
    float gi = g[i];
    state[i] = b1 * state[i] + c1 * gi;
    float vi = b2 * state[n + i] + c2 * gi * gi;
    state[n + i] = vi;
    if (vi > state[2 * n + i]) state[2 * n + i] = vi;
}

extern "C" __global__ void vo_amsgrad_param(float* p, const float* state, unsigned long long n,
                                            float step, float ib2, float eps) {
    unsigned long long i = (unsigned long long)blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= n) return;
    p[i] -= step * state[i] / (sqrtf(state[2 * n + i]) * ib2 + eps);
}
