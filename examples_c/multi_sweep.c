/* Several sweeps with their poses: the history gives the network motion, and each past sweep is
 * moved into the newest sweep's frame by the poses. Segments the last sweep.
 * usage: multi_sweep WEIGHTS.safetensors POSES.txt SWEEP.bin... (one KITTI pose line per sweep) */
#include "common.h"

int main(int argc, char **argv) {
    osis_engine *engine = NULL;
    osis_result *result = NULL;
    osis_options options;
    FILE *poses;
    int i;
    if (argc < 4) {
        fprintf(stderr, "usage: %s WEIGHTS.safetensors POSES.txt SWEEP.bin...\n", argv[0]);
        return 2;
    }
    osis_options_default(&options);
    options.min_unknown_points = 20; /* report only unknown objects of 20 points or more */
    check(osis_create(argv[1], &options, &engine), "osis_create");
    poses = fopen(argv[2], "r");
    if (!poses) {
        fprintf(stderr, "cannot open %s\n", argv[2]);
        return 1;
    }
    for (i = 3; i < argc; i++) {
        double pose[16] = {0};
        size_t count, stride = stride_of(argv[i]);
        float *points;
        int k;
        for (k = 0; k < 12; k++) {
            if (fscanf(poses, "%lf", &pose[k]) != 1) {
                fprintf(stderr, "%s: too few pose lines\n", argv[2]);
                return 1;
            }
        }
        pose[15] = 1.0;
        points = read_floats(argv[i], &count);
        /* 10 Hz: 100 ms between sweeps */
        check(osis_push_sweep(engine, points, count / stride, stride, (int64_t)(i - 3) * 100000000, pose),
              "osis_push_sweep");
        free(points);
    }
    fclose(poses);
    printf("history: %zu sweeps\n", osis_num_sweeps(engine));
    check(osis_segment(engine, &result), "osis_segment");
    print_instances(engine, result);
    osis_result_free(result);
    osis_free(engine);
    return 0;
}
