#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <immintrin.h>
#include <cmath>
#include <limits>
#include <vector>

extern "C" __m256 _ZGVdN8v_expf(__m256);  // glibc's libmvec

namespace {

inline void norm_relu(const float* x, float* y, const float* w, const float* b, int64_t h, float eps) {
  float s = 0.f;
#pragma omp simd reduction(+ : s)
  for (int64_t k = 0; k < h; ++k) s += x[k];
  const float mean = s / h;
  float ss = 0.f;
#pragma omp simd reduction(+ : ss)
  for (int64_t k = 0; k < h; ++k) { const float d = x[k] - mean; ss += d * d; }
  const float rstd = 1.f / std::sqrt(ss / h + eps);
#pragma omp simd
  for (int64_t k = 0; k < h; ++k) { const float v = (x[k] - mean) * rstd * w[k] + b[k]; y[k] = v > 0.f ? v : 0.f; }
}

inline void exp_inplace(float* x, int64_t h) {
  int64_t k = 0;
  for (; k + 8 <= h; k += 8) _mm256_storeu_ps(x + k, _ZGVdN8v_expf(_mm256_loadu_ps(x + k)));
  for (; k < h; ++k) x[k] = std::exp(x[k]);
}

}  // namespace

// out [Nd*K, h] = sum_j softmax_j(phi3(g_ij)) (g_ij W3) / ... (no W3 bias: added where a target has edges)
torch::Tensor chain(torch::Tensor dst_part, c10::optional<torch::Tensor> src_part, torch::Tensor edge_part,
                    torch::Tensor src, torch::Tensor dst, torch::Tensor ptr, int64_t copies, bool dst_per_edge,
                    torch::Tensor ln2_w, torch::Tensor ln2_b, double eps2, torch::Tensor wl, torch::Tensor bl,
                    torch::Tensor wv, torch::Tensor ln3_w, torch::Tensor ln3_b, double eps3, torch::Tensor w2,
                    torch::Tensor vbias, int64_t block_rows) {
  const int64_t h = dst_part.size(1), nd = ptr.numel() - 1;
  auto out = torch::zeros({nd * copies, h}, dst_part.options());
  const int64_t* P = ptr.data_ptr<int64_t>();
  const int64_t* SRC = src.data_ptr<int64_t>();
  const int64_t* DST = dst.data_ptr<int64_t>();
  const float* D = dst_part.data_ptr<float>();
  const float* S = src_part.has_value() ? src_part->data_ptr<float>() : nullptr;
  const float* EP = edge_part.data_ptr<float>();
  const float *g2 = ln2_w.data_ptr<float>(), *b2 = ln2_b.data_ptr<float>();
  const float *g3 = ln3_w.data_ptr<float>(), *b3 = ln3_b.data_ptr<float>();
  const float* VB = vbias.data_ptr<float>();
  float* O = out.data_ptr<float>();
  auto wlt = wl.t(), wvt = wv.t(), w2t = w2.t();
  std::vector<int64_t> starts{0};
  int64_t rows = 0;
  for (int64_t i = 0; i < nd; ++i) {
    const int64_t r = (P[i + 1] - P[i]) * copies;
    if (rows > 0 && rows + r > block_rows) { starts.push_back(i); rows = 0; }
    rows += r;
  }
  starts.push_back(nd);
  const int64_t nblocks = static_cast<int64_t>(starts.size()) - 1;
  at::parallel_for(0, nblocks, 1, [&](int64_t blk0, int64_t blk1) {
    std::vector<float> tmp(h), mx(h), den(h), num(h);
    for (int64_t blk = blk0; blk < blk1; ++blk) {
      const int64_t t0 = starts[blk], t1 = starts[blk + 1], e0 = P[t0], e1 = P[t1];
      const int64_t R = (e1 - e0) * copies;
      if (R == 0) continue;
      auto opts = dst_part.options();
      auto A = torch::empty({R, h}, opts), Z = torch::empty({R, h}, opts), V = torch::empty({R, h}, opts);
      float *a = A.data_ptr<float>(), *z = Z.data_ptr<float>(), *v = V.data_ptr<float>();
      for (int64_t e = e0; e < e1; ++e) {
        const float* sp = S ? S + SRC[e] * h : nullptr;
        const float* ep = EP + e * h;
        for (int64_t c = 0; c < copies; ++c) {
          const float* dp = dst_per_edge ? D + e * h : D + (DST[e] * copies + c) * h;
          if (sp) {
#pragma omp simd
            for (int64_t k = 0; k < h; ++k) tmp[k] = dp[k] + sp[k] + ep[k];
          } else {
#pragma omp simd
            for (int64_t k = 0; k < h; ++k) tmp[k] = dp[k] + ep[k];
          }
          norm_relu(tmp.data(), a + ((e - e0) * copies + c) * h, g2, b2, h, static_cast<float>(eps2));
        }
      }
      at::addmm_out(Z, bl, A, wlt);
      at::mm_out(V, A, wvt);
      for (int64_t r = 0; r < R; ++r) norm_relu(z + r * h, z + r * h, g3, b3, h, static_cast<float>(eps3));
      at::mm_out(A, Z, w2t);  // logits
      for (int64_t i = t0; i < t1; ++i) {
        const int64_t n0 = P[i], n1 = P[i + 1];
        if (n1 == n0) continue;
        for (int64_t c = 0; c < copies; ++c) {
          std::fill(mx.begin(), mx.end(), -std::numeric_limits<float>::infinity());
          for (int64_t e = n0; e < n1; ++e) {
            const float* l = a + ((e - e0) * copies + c) * h;
#pragma omp simd
            for (int64_t k = 0; k < h; ++k) mx[k] = l[k] > mx[k] ? l[k] : mx[k];
          }
          std::fill(den.begin(), den.end(), 0.f);
          std::fill(num.begin(), num.end(), 0.f);
          for (int64_t e = n0; e < n1; ++e) {
            float* l = a + ((e - e0) * copies + c) * h;
            const float* vv = v + ((e - e0) * copies + c) * h;
#pragma omp simd
            for (int64_t k = 0; k < h; ++k) l[k] -= mx[k];
            exp_inplace(l, h);
#pragma omp simd
            for (int64_t k = 0; k < h; ++k) { den[k] += l[k]; num[k] += l[k] * vv[k]; }
          }
          float* o = O + (i * copies + c) * h;
#pragma omp simd
          for (int64_t k = 0; k < h; ++k) o[k] = num[k] / den[k] + VB[k];
        }
      }
    }
  });
  return out;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("chain", &chain); }
