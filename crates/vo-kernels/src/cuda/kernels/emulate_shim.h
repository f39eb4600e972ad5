// Host emulation of the CUDA launch model, for the tests in cuda/emulate.rs only: the kernels of
// this folder compile as C++ and run on the CPU, one std::thread per CUDA thread, the blocks one
// after another (so a kernel's `__shared__` array, a static here, belongs to the running block),
// __syncthreads() a barrier of the block, atomicAdd under one lock. Issue 23.
#include <barrier>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <string>
#include <thread>
#include <vector>
#include <math.h>

struct dim3 { unsigned x = 1, y = 1, z = 1; };
thread_local dim3 threadIdx, blockIdx;
dim3 blockDim, gridDim;
static std::barrier<>* g_block_barrier = nullptr;
static std::mutex g_atomic;

#define __global__
#define __device__
#define __shared__ static

inline void __syncthreads() { g_block_barrier->arrive_and_wait(); }
inline double atomicAdd(double* p, double v) {
    std::lock_guard<std::mutex> l(g_atomic);
    double old = *p;
    *p = old + v;
    return old;
}
inline unsigned __float_as_uint(float f) { unsigned u; std::memcpy(&u, &f, 4); return u; }
inline long long __double_as_longlong(double d) { long long u; std::memcpy(&u, &d, 8); return u; }

template <class F> void launch(dim3 grid, dim3 block, F f) {
    gridDim = grid;
    blockDim = block;
    for (unsigned by = 0; by < grid.y; ++by)
        for (unsigned bx = 0; bx < grid.x; ++bx) {
            std::barrier<> bar(block.x);
            g_block_barrier = &bar;
            std::vector<std::thread> ts;
            for (unsigned tx = 0; tx < block.x; ++tx)
                ts.emplace_back([=] {
                    blockIdx = dim3{bx, by, 1};
                    threadIdx = dim3{tx, 0, 0};
                    f();
                });
            for (auto& t : ts) t.join();
        }
}
// One-dimensional launch over n threads in blocks of 256 (as cuda/mod.rs's grid_1d).
template <class F> void launch1(unsigned long long n, F f) {
    unsigned blocks = (unsigned)((n + 255) / 256);
    launch(dim3{blocks ? blocks : 1, 1, 1}, dim3{256, 1, 1}, f);
}

template <class T> std::vector<T> rd(const char* name) {
    std::string p = std::string("in_") + name + ".bin";
    FILE* f = std::fopen(p.c_str(), "rb");
    if (!f) { std::perror(p.c_str()); std::exit(2); }
    std::vector<T> v;
    T x;
    while (std::fread(&x, sizeof(T), 1, f) == 1) v.push_back(x);
    std::fclose(f);
    return v;
}
template <class T> void wr(const std::string& name, const std::vector<T>& v) {
    std::string p = "out_" + name + ".bin";
    FILE* f = std::fopen(p.c_str(), "wb");
    std::fwrite(v.data(), sizeof(T), v.size(), f);
    std::fclose(f);
}
