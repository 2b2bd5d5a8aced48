// CSR matrices as kernel arguments, shared by the sparse CPU kernels (amg_vcycle,
// lu_solve): a matrix is (indptr, indices, data), indptr int32 or int64 of length
// rows + 1, indices of the same dtype, data float64, all on the CPU.  `op` names the
// kernel and `what` the argument in the errors.
#pragma once

#include <ATen/core/Tensor.h>

#include <cstdint>

namespace torch_flatten {

// Shapes and dtypes of a CSR matrix with `rows` rows.
inline void check_csr(const at::Tensor& indptr, const at::Tensor& indices,
                      const at::Tensor& data, int64_t rows, const char* op, const char* what) {
  TORCH_CHECK(indptr.dim() == 1 && indptr.size(0) == rows + 1, op, ": ", what,
              " indptr must have ", rows + 1, " entries, got ", indptr.sizes());
  TORCH_CHECK(indptr.scalar_type() == at::kInt || indptr.scalar_type() == at::kLong,
              op, ": ", what, " indptr must be int32 or int64");
  TORCH_CHECK(indices.scalar_type() == indptr.scalar_type(), op, ": ", what,
              " indices must have the dtype of indptr");
  TORCH_CHECK(data.scalar_type() == at::kDouble, op, ": ", what, " data must be float64");
  TORCH_CHECK(indices.dim() == 1 && data.dim() == 1 && indices.size(0) == data.size(0),
              op, ": ", what, " indices and data must be 1-D of one length");
  TORCH_CHECK(indptr.device().is_cpu() && indices.device().is_cpu() && data.device().is_cpu(),
              op, ": ", what, " must be on the CPU");
}

// A (rows, q) float64 field on the CPU.
inline void check_field(const at::Tensor& f, int64_t rows, const char* op, const char* what) {
  TORCH_CHECK(f.dim() == 2 && f.size(0) == rows, op, ": ", what, " must be (", rows,
              ", q), got ", f.sizes());
  TORCH_CHECK(f.scalar_type() == at::kDouble && f.device().is_cpu(), op, ": ", what,
              " must be float64 on the CPU");
}

template <typename index_t>
void check_indptr(const at::Tensor& indptr, int64_t nnz, const char* op, const char* what) {
  const index_t* p = indptr.data_ptr<index_t>();
  const int64_t rows = indptr.size(0) - 1;
  TORCH_CHECK(p[0] == 0 && p[rows] == nnz, op, ": ", what,
              " indptr must run from 0 to nnz = ", nnz);
  for (int64_t i = 0; i < rows; ++i)
    TORCH_CHECK(p[i] <= p[i + 1], op, ": ", what, " indptr must not decrease");
}

struct Csr {
  at::Tensor indptr, indices, data;
};

// The checked, contiguous arrays of a CSR argument.
inline Csr csr_inputs(const at::Tensor& indptr, const at::Tensor& indices,
                      const at::Tensor& data, int64_t rows, const char* op, const char* what) {
  check_csr(indptr, indices, data, rows, op, what);
  Csr m{indptr.contiguous(), indices.contiguous(), data.contiguous()};
  if (m.indptr.scalar_type() == at::kInt) {
    check_indptr<int32_t>(m.indptr, m.indices.size(0), op, what);
  } else {
    check_indptr<int64_t>(m.indptr, m.indices.size(0), op, what);
  }
  return m;
}

// f(indptr, indices) with the pointers of the matrix's index dtype.
template <typename F>
void with_index(const Csr& m, F&& f) {
  if (m.indptr.scalar_type() == at::kInt)
    f(m.indptr.data_ptr<int32_t>(), m.indices.data_ptr<int32_t>());
  else
    f(m.indptr.data_ptr<int64_t>(), m.indices.data_ptr<int64_t>());
}

}  // namespace torch_flatten
