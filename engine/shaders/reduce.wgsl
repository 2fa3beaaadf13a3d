// Workgroup-wide reductions. With SUBGROUPS each subgroup reduces in registers first and only one
// value per subgroup goes through workgroup memory; without, a shared-memory tree of log2(WG) steps.
// (naga has no subgroupElect, so the first lane is found by its subgroup_invocation_id.)
// Every invocation of the workgroup must call these in uniform control flow.

var<workgroup> red_buf: array<f32, WG>;

struct Lane {
    lid: u32,
#if SUBGROUPS
    sg_id: u32,
    sg_count: u32,
    sg_lane: u32,
#endif
}

#if SUBGROUPS
fn wg_sum(v: f32, lane: Lane) -> f32 {
    let s = subgroupAdd(v);
    if (lane.sg_lane == 0u) {
        red_buf[lane.sg_id] = s;
    }
    workgroupBarrier();
    var t = 0.0;
    for (var i = 0u; i < lane.sg_count; i++) {
        t += red_buf[i];
    }
    workgroupBarrier();
    return t;
}

fn wg_max(v: f32, lane: Lane) -> f32 {
    let s = subgroupMax(v);
    if (lane.sg_lane == 0u) {
        red_buf[lane.sg_id] = s;
    }
    workgroupBarrier();
    var t = red_buf[0];
    for (var i = 1u; i < lane.sg_count; i++) {
        t = max(t, red_buf[i]);
    }
    workgroupBarrier();
    return t;
}
#else
fn wg_sum(v: f32, lane: Lane) -> f32 {
    red_buf[lane.lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lane.lid < s) {
            red_buf[lane.lid] += red_buf[lane.lid + s];
        }
        workgroupBarrier();
    }
    let t = red_buf[0];
    workgroupBarrier();
    return t;
}

fn wg_max(v: f32, lane: Lane) -> f32 {
    red_buf[lane.lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lane.lid < s) {
            red_buf[lane.lid] = max(red_buf[lane.lid], red_buf[lane.lid + s]);
        }
        workgroupBarrier();
    }
    let t = red_buf[0];
    workgroupBarrier();
    return t;
}
#endif
