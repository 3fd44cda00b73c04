/* Small helpers shared by the examples: read a float32 point file, die with the library's message. */
#ifndef OSIS_EXAMPLES_COMMON_H
#define OSIS_EXAMPLES_COMMON_H

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "osis.h"

static inline void check(int32_t status, const char *what) {
    if (status != OSIS_OK) {
        fprintf(stderr, "%s failed: %s: %s\n", what, osis_status_name(status), osis_last_error_message());
        exit(1);
    }
}

/* Read a raw float32 file; returns the values (caller frees) and their count. */
static inline float *read_floats(const char *path, size_t *count) {
    FILE *f = fopen(path, "rb");
    long size;
    float *data;
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        exit(1);
    }
    fseek(f, 0, SEEK_END);
    size = ftell(f);
    fseek(f, 0, SEEK_SET);
    data = (float *)malloc(size > 0 ? (size_t)size : 1);
    if (!data || fread(data, 1, (size_t)size, f) != (size_t)size) {
        fprintf(stderr, "cannot read %s\n", path);
        exit(1);
    }
    fclose(f);
    *count = (size_t)size / sizeof(float);
    return data;
}

/* Floats per point: nuScenes .pcd.bin has 5, KITTI .bin 4. */
static inline size_t stride_of(const char *path) {
    size_t n = strlen(path);
    return (n >= 8 && strcmp(path + n - 8, ".pcd.bin") == 0) ? 5 : 4;
}

static inline void print_instances(const osis_engine *engine, const osis_result *result) {
    size_t i, n = osis_result_num_instances(result);
    osis_timings t;
    printf("%zu points, %zu instances\n", osis_result_num_points(result), n);
    for (i = 0; i < n; i++) {
        osis_instance inst;
        check(osis_result_get_instance(result, i, &inst), "osis_result_get_instance");
        printf("  #%u %-10s %6u points  score %.3f  centroid (%.1f, %.1f, %.1f)\n", inst.id,
               osis_class_name(engine, inst.class_id), inst.num_points, inst.score, inst.centroid[0],
               inst.centroid[1], inst.centroid[2]);
    }
    check(osis_result_get_timings(result, &t), "osis_result_get_timings");
    printf("total %.1f ms (network %.1f ms)\n", t.total_ms, t.network_ms);
}

#endif
