// torch_flatten._C: the schemas of the fused kernels, torch.ops.torch_flatten_C.*.
//
// Defined once here; each kernel registers itself under its dispatch key in its own file,
// as pytorch/extension-cpp does: TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) in
// <op>/<op>_cpu.cpp and TORCH_LIBRARY_IMPL(torch_flatten_C, CUDA, m) in <op>/<op>.cu (the
// .cu files are compiled only in a CUDA build).  The dispatcher then picks the kernel by
// the tensors' device; a device without one raises NotImplementedError, and
// torch_flatten/_ext.py asks the dispatcher which keys have kernels before calling.
// torch_flatten/ops.py wraps these in the Python custom ops torch.ops.torch_flatten.*
// (fake tensors, autograd, reference fallback).  Importing the module (an empty Python
// module, see PyInit__C) runs the registrations.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include <Python.h>
#include <torch/library.h>

TORCH_LIBRARY(torch_flatten_C, m) {
  m.def("sd_density(Tensor verts, Tensor tets, Tensor rest_inv) -> Tensor");
  m.def("sd_density_backward(Tensor grad_density, Tensor verts, Tensor tets, "
        "Tensor rest_inv) -> Tensor");
  m.def("sd_energy_fused(Tensor verts, Tensor tets, Tensor rest_inv, Tensor weights) "
        "-> Tensor");
  m.def("sd_energy_and_grad(Tensor verts, Tensor tets, Tensor rest_inv, Tensor weights) "
        "-> (Tensor, Tensor)");
  m.def("flip_free_step(Tensor verts, Tensor direction, Tensor tets) -> Tensor");
  m.def("flip_free_step_min(Tensor verts, Tensor direction, Tensor tets) -> Tensor");
  m.def("sd_hessian_vector(Tensor v, Tensor tets, Tensor u, Tensor rv, Tensor lam_sym, "
        "Tensor lam_anti) -> Tensor");
  m.def("sd_hessian_frames(Tensor verts, Tensor tets, Tensor rest_inv, Tensor weights, "
        "bool clamp) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("amg_smooth_down(Tensor a_indptr, Tensor a_indices, Tensor a_data, Tensor r_indptr, "
        "Tensor r_indices, Tensor r_data, Tensor b, int sweeps) -> (Tensor, Tensor)");
  m.def("amg_smooth_up(Tensor a_indptr, Tensor a_indices, Tensor a_data, Tensor p_indptr, "
        "Tensor p_indices, Tensor p_data, Tensor x, Tensor e, Tensor b, int sweeps) -> Tensor");
  m.def("lu_solve(Tensor l_indptr, Tensor l_indices, Tensor l_data, Tensor u_indptr, "
        "Tensor u_indices, Tensor u_data, Tensor u_diag, Tensor perm_r, Tensor perm_c, "
        "Tensor b) -> Tensor");
  m.def("newton_pcg(Tensor g, Tensor tets, Tensor u, Tensor rv, Tensor lam_sym, "
        "Tensor lam_anti, Tensor t_indptr, Tensor t_indices, Tensor t_data, Tensor fixed, "
        "Tensor vert_mesh, Tensor gn, Tensor eta, Tensor l_indptr, Tensor l_indices, "
        "Tensor l_data, Tensor u_indptr, Tensor u_indices, Tensor u_data, Tensor u_diag, "
        "Tensor perm_r, Tensor perm_c, int cg_max, float model_stop) -> (Tensor, Tensor)");
  m.def("newton_pcg_amg(Tensor g, Tensor tets, Tensor u, Tensor rv, Tensor lam_sym, "
        "Tensor lam_anti, Tensor t_indptr, Tensor t_indices, Tensor t_data, Tensor fixed, "
        "Tensor vert_mesh, Tensor gn, Tensor eta, Tensor[] levels, Tensor coarse, "
        "Tensor dense, Tensor ct_indptr, Tensor ct_indices, Tensor ct_data, Tensor w, "
        "Tensor s_chol, int sweeps, int cg_max, float model_stop) -> (Tensor, Tensor)");
  m.def("ldl_factor(Tensor indptr, Tensor indices, Tensor data, Tensor order) -> (Tensor, "
        "Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  m.def("nd_order(Tensor indptr, Tensor indices, Tensor last, int leaf) -> Tensor");
  m.def("sd_hessian_blocks(Tensor u, Tensor rv, Tensor lam_sym, Tensor lam_anti) -> Tensor");
}

extern "C" {
// `import torch_flatten._C` needs a module init; the module itself is empty (the ops are
// reached through torch.ops.torch_flatten_C), as in pytorch/extension-cpp.
PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {
      PyModuleDef_HEAD_INIT, "_C", "torch_flatten fused kernels (see torch.ops.torch_flatten_C)",
      -1, nullptr};
  return PyModule_Create(&module_def);
}
}
