/* LayerNorm -> ReLU -> polyline max-pool of one subgraph layer (paper §3.2), forward and backward, in one pass
 * over the [V, D] rows each (vectornet/kernels/__init__.py builds and loads this file; vectornet/model/subgraph.py
 * calls it).
 *
 * Rows are grouped by polyline: polyline p owns rows offsets[p] .. offsets[p + 1] - 1 (the batch's
 * vector_polyline is non-decreasing), so each polyline is pooled by one thread, without atomics. Work is split
 * over polylines with a static schedule, so for a given thread count the per-thread partial sums, and so every
 * result, are the same on every run.
 *
 * Built without FMA contraction: the backward recomputes y = xhat * gamma + beta and compares it with the pooled
 * maximum, which must be bit for bit the value the forward pooled.
 */
#include <math.h>
#include <stdint.h>
#include <string.h>
#include <omp.h>

#define VN_MAX_D 1024
#define VN_INLINE static inline __attribute__((always_inline))

/* xhat = (x - mean) / sqrt(var + eps) of one row x = z + base (base may be NULL), as torch's layer_norm (biased
 * variance); returns 1/sqrt(var + eps). */
VN_INLINE float norm_row(const float *restrict z, const float *restrict base, float *restrict xhat,
                         const int64_t D, const float eps) {
    float sum = 0.f;
#pragma omp simd reduction(+ : sum)
    for (int64_t d = 0; d < D; ++d) {
        const float x = base ? z[d] + base[d] : z[d];
        xhat[d] = x;
        sum += x;
    }
    const float mean = sum / (float)D;
    float squares = 0.f;
#pragma omp simd reduction(+ : squares)
    for (int64_t d = 0; d < D; ++d) {
        const float c = xhat[d] - mean;
        xhat[d] = c;
        squares += c * c;
    }
    const float rstd = 1.f / sqrtf(squares / (float)D + eps);
#pragma omp simd
    for (int64_t d = 0; d < D; ++d) xhat[d] *= rstd;
    return rstd;
}

VN_INLINE void forward_polyline(const int64_t begin, const int64_t end, const int64_t D, float *z,
                                const float *restrict base, float *out, float *restrict rstd, float *restrict pool,
                                const float *restrict gamma, const float *restrict beta, const float eps) {
    float xhat[VN_MAX_D];
    /* ReLU output is >= 0, so 0 is the max-pool's identity, and an empty polyline pools to 0. */
    for (int64_t d = 0; d < D; ++d) pool[d] = 0.f;
    for (int64_t i = begin; i < end; ++i) {
        float *row = z + i * D;
        const float r = base ? norm_row(row, base, xhat, D, eps) : norm_row(row, NULL, xhat, D, eps);
        if (rstd) {
            memcpy(row, xhat, (size_t)D * sizeof(float));
            rstd[i] = r;
        }
        if (out) {
            float *o = out + i * D; /* may be row itself (inference) */
#pragma omp simd
            for (int64_t d = 0; d < D; ++d) {
                const float y = xhat[d] * gamma[d] + beta[d];
                const float v = y > 0.f ? y : 0.f;
                o[d] = v;
                pool[d] = v > pool[d] ? v : pool[d];
            }
        } else {
#pragma omp simd
            for (int64_t d = 0; d < D; ++d) {
                const float y = xhat[d] * gamma[d] + beta[d];
                pool[d] = y > pool[d] ? y : pool[d];
            }
        }
    }
}

/* Forward of P polylines of D features. The pre-LayerNorm rows are x = z + base[p] for the rows of polyline p,
 * z [V, D], base [P, D] with base_stride D or [D] with base_stride 0 (or NULL: x = z). Writes pooled [P, D], the
 * per-polyline max of relu(layer_norm(x)); out [V, D] = relu(layer_norm(x)) unless out is NULL (out may be z);
 * unless rstd is NULL, z <- xhat (the normalised rows) and rstd [V], which the backward takes. */
void vn_norm_relu_pool_forward(const int64_t P, const int64_t D, const int64_t *restrict offsets, float *z,
                               const float *restrict base, const int64_t base_stride, float *out, float *restrict rstd, float *restrict pooled,
                               const float *restrict gamma, const float *restrict beta, const float eps,
                               const int threads) {
#pragma omp parallel for num_threads(threads) schedule(static)
    for (int64_t p = 0; p < P; ++p) {
        const float *row_base = base ? base + p * base_stride : NULL;
        if (D == 64)
            forward_polyline(offsets[p], offsets[p + 1], 64, z, row_base, out, rstd, pooled + p * 64, gamma, beta,
                             eps);
        else
            forward_polyline(offsets[p], offsets[p + 1], D, z, row_base, out, rstd, pooled + p * D, gamma, beta,
                             eps);
    }
}

/* dL/dy of one row, y = xhat * gamma + beta: the upstream gradient of relu(y) (if any), plus the polyline's
 * pooled gradient where y attains the pooled max, all masked by the ReLU (y > 0). Every attaining row gets the
 * pooled gradient whole (ties happen only at 0, where the ReLU masks them). Accumulates LayerNorm's parameter
 * gradients; returns sums of gamma * dL/dy and of gamma * dL/dy * xhat in m[0], m[1]. */
VN_INLINE void grad_y(const float *restrict x, const float *restrict up, const float *restrict pool,
                      const float *restrict grad_pool, const float *restrict gamma, const float *restrict beta,
                      float *restrict g, float *restrict grad_gamma, float *restrict grad_beta,
                      const int64_t D, float *restrict m) {
    float m1 = 0.f, m2 = 0.f;
#pragma omp simd reduction(+ : m1, m2)
    for (int64_t d = 0; d < D; ++d) {
        const float y = x[d] * gamma[d] + beta[d];
        float v = up ? up[d] : 0.f;
        if (grad_pool) v += y == pool[d] ? grad_pool[d] : 0.f;
        v = y > 0.f ? v : 0.f;
        grad_gamma[d] += v * x[d];
        grad_beta[d] += v;
        const float gx = v * gamma[d];
        g[d] = gx;
        m1 += gx;
        m2 += gx * x[d];
    }
    m[0] = m1;
    m[1] = m2;
}

VN_INLINE void backward_polyline(const int64_t begin, const int64_t end, const int64_t D,
                                 const float *restrict xhat, const float *restrict rstd,
                                 const float *restrict gamma, const float *restrict beta,
                                 const float *restrict pool, const float *restrict grad_out,
                                 const float *restrict grad_pool, float *restrict grad_z,
                                 float *restrict grad_base, float *restrict grad_gamma,
                                 float *restrict grad_beta) {
    float g[VN_MAX_D];
    float m[2];
    for (int64_t d = 0; d < D; ++d) grad_base[d] = 0.f;
    for (int64_t i = begin; i < end; ++i) {
        const float *x = xhat + i * D;
        const float *up = grad_out ? grad_out + i * D : NULL;
        /* Specialised on which gradients exist, so that the loop has no branch. */
        if (up && grad_pool)
            grad_y(x, up, pool, grad_pool, gamma, beta, g, grad_gamma, grad_beta, D, m);
        else if (up)
            grad_y(x, up, pool, NULL, gamma, beta, g, grad_gamma, grad_beta, D, m);
        else
            grad_y(x, NULL, pool, grad_pool, gamma, beta, g, grad_gamma, grad_beta, D, m);
        const float mean_g = m[0] / (float)D, mean_gx = m[1] / (float)D, r = rstd[i];
        float *gz = grad_z + i * D;
#pragma omp simd
        for (int64_t d = 0; d < D; ++d) {
            const float v = r * (g[d] - mean_g - x[d] * mean_gx);
            gz[d] = v;
            grad_base[d] += v;
        }
    }
}

/* Backward of vn_norm_relu_pool_forward (xhat, rstd and pooled as it wrote them). grad_out [V, D] (the gradient
 * of out) and grad_pooled [P, D] may each be NULL, not both. Writes grad_z [V, D] (of the pre-LayerNorm rows),
 * grad_base [P, D] (grad_z summed per polyline: the gradient of a per-polyline term of z) and, per thread t,
 * partial[t, 0, :] and partial[t, 1, :], that thread's share of the gradients of gamma and beta ([threads, 2, D],
 * written here). */
void vn_norm_relu_pool_backward(const int64_t P, const int64_t D, const int64_t *restrict offsets,
                                const float *restrict xhat, const float *restrict rstd,
                                const float *restrict gamma, const float *restrict beta,
                                const float *restrict pooled, const float *restrict grad_out,
                                const float *restrict grad_pooled, float *restrict grad_z,
                                float *restrict grad_base, float *restrict partial, const int threads) {
    memset(partial, 0, (size_t)threads * 2 * (size_t)D * sizeof(float));
#pragma omp parallel num_threads(threads)
    {
        float *grad_gamma = partial + (int64_t)omp_get_thread_num() * 2 * D;
        float *grad_beta = grad_gamma + D;
#pragma omp for schedule(static)
        for (int64_t p = 0; p < P; ++p) {
            const float *grad_pool = grad_pooled ? grad_pooled + p * D : NULL;
            if (D == 64)
                backward_polyline(offsets[p], offsets[p + 1], 64, xhat, rstd, gamma, beta, pooled + p * 64,
                                  grad_out, grad_pool, grad_z, grad_base + p * 64, grad_gamma, grad_beta);
            else
                backward_polyline(offsets[p], offsets[p + 1], D, xhat, rstd, gamma, beta, pooled + p * D,
                                  grad_out, grad_pool, grad_z, grad_base + p * D, grad_gamma, grad_beta);
        }
    }
}

int vn_max_features(void) { return VN_MAX_D; }
