"""benchmarks.perf.graft_ops's HLO counting on a module's text (no compile).

  pytest tests/test_graft_ops.py
"""


def test_graft_ops_counts_what_runs_inside_the_loop_body():
    """benchmarks.perf.graft_ops.count_loop_body on a module's text: the while body's instructions that run
    (not its parameter, tuple and get-tuple-element), and the data moves among them."""
    from benchmarks.perf.graft_ops import count_loop_body

    hlo = """HloModule m

%body.7 (arg: (s32[], f32[4,8])) -> (s32[], f32[4,8]) {
  %arg = (s32[], f32[4,8]) parameter(0)
  %h = f32[4,8]{1,0} get-tuple-element(%arg), index=1
  %copy_bitcast_fusion.2 = f32[8,8]{1,0} fusion(%h), kind=kLoop, calls=%fused_computation.1
  %transpose_copy_fusion = f32[8,4]{1,0} fusion(%h), kind=kLoop, calls=%fused_computation.2
  %dot.3 = f32[4,8]{1,0} dot(%h, %copy_bitcast_fusion.2), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  %add_fusion = s32[] fusion(%arg), kind=kLoop, calls=%fused_computation.3
  ROOT %tuple = (s32[], f32[4,8]) tuple(%add_fusion, %dot.3)
}

ENTRY %main (p: f32[4,8]) -> f32[4,8] {
  %p = f32[4,8]{1,0} parameter(0)
  %w = (s32[], f32[4,8]) while(%init), condition=%cond.5, body=%body.7
}
"""
    assert count_loop_body(hlo) == {"kernels": 4, "copies": 2}
