"""The kernel count of benchmarks.experiments.launch_floor on optimised HLO text: what it counts
as a kernel (tuple-typed results included), what it leaves out, and its while loops' trips."""
from benchmarks.experiments.launch_floor import kernel_counts

# The shape of XLA GPU's optimised HLO: fused computations, an entry with a multi-output fusion,
# a Pallas (Triton) custom call with a tuple result and an /*index=*/ comment, a copy, and one
# while loop whose body has two kernels and whose condition has one.
HLO = """HloModule jit__tick, is_scheduled=true

%fused_a (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(%p)
}

%body.1 (c: (f32[4], s32[])) -> (f32[4], s32[]) {
  %c = (f32[4]{0}, s32[]) parameter(0)
  %x = f32[4]{0} get-tuple-element(%c), index=0
  %i = s32[] get-tuple-element(%c), index=1
  %f1 = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused_a
  %k = (f32[4]{0}, f32[4]{0}) custom-call(%f1), custom_call_target="__gpu$xla.gpu.triton"
  %y = f32[4]{0} get-tuple-element(%k), index=0
  %one = s32[] constant(1)
  %j = s32[] add(%i, %one)
  ROOT %t = (f32[4]{0}, s32[]) tuple(%y, %j)
}

%cond.1 (c: (f32[4], s32[])) -> pred[] {
  %c = (f32[4]{0}, s32[]) parameter(0)
  %i = s32[] get-tuple-element(%c), index=1
  %n = s32[] constant(3)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

ENTRY %main.9 (x: f32[4], w: f32[4]) -> (f32[4], s32[]) {
  %x = f32[4]{0} parameter(0)
  %w = f32[4]{0} parameter(1)
  %m = (f32[4]{0}, f32[4]{0}, /*index=2*/f32[4]{0}) fusion(%x, %w), kind=kLoop, calls=%fused_a
  %a = f32[4]{0} get-tuple-element(%m), index=0
  %cp = f32[4]{0} copy(%a)
  %z = s32[] constant(0)
  %init = (f32[4]{0}, s32[]) tuple(%cp, %z)
  %loop = (f32[4]{0}, s32[]) while(%init), condition=%cond.1, body=%body.1
  %bt = f32[4]{0} bitcast(%w)
  ROOT %r = (f32[4]{0}, s32[]) custom-call(%bt), custom_call_target="__gpu$xla.gpu.triton"
}
"""


def test_kernel_counts_tuple_results_and_loop_trips():
    counts = kernel_counts(HLO)
    # entry: the multi-output fusion, the copy, the root custom call (not parameters,
    # get-tuple-element, constants, tuple, the while itself or the bitcast)
    assert counts["outside_loops"] == 3
    # one trip: the body's fusion, custom call and the counter's add; the condition's compare
    assert counts["per_trip"] == [4]
