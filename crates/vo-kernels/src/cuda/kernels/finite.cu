// vo's CUDA kernels: the NaN/Inf flag. Compiled at run time with NVRTC (cuda/mod.rs); see
// cuda/finite.rs for what each kernel computes and why. Issue 23.
extern "C" __global__ void vo_flag_one(float* flag) { flag[0] = 1.0f; }

// Exponent bits all ones: NaN or ±Inf (no header needed for the test).
extern "C" __global__ void vo_all_finite(const float* x, unsigned long long n, float* flag) {
    unsigned long long stride = (unsigned long long)gridDim.x * blockDim.x;
    for (unsigned long long i = (unsigned long long)blockIdx.x * blockDim.x + threadIdx.x; i < n;
         i += stride) {
        if ((__float_as_uint(x[i]) & 0x7f800000u) == 0x7f800000u) {
            flag[0] = 0.0f;
        }
    }
}
