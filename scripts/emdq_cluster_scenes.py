#!/usr/bin/env python3
# Synthetic planar scenes with mismatch clusters (docs/emdq.md "Local consensus"), in the MAGSAC pts
# format (x1 y1 1 x2 y2 1 label; label 1 inlier, 0 gross outlier, 2 cluster member, 3 near miss) plus
# the homography (x1 ~ H x2, the MAGSAC "adam" one), for nrslam_match_eval --pts FILE --model FILE.
#   scripts/emdq_cluster_scenes.py clusters:N_IN:N_CLUSTERS:SIZE:N_OUT:NOISE SEED OUT_PREFIX
#   scripts/emdq_cluster_scenes.py graflike:N_IN:CLUSTER_SIZE:N_NEAR:N_OUT:NOISE SEED OUT_PREFIX
# clusters: inliers over the frame, clusters of mutually consistent mismatches 8-15 px off within
# 25 px of their centre, gross outliers >= 40 px off. graflike (few matches, as graf 1->4): 3 of the
# inliers within 40 px of one cluster shifted 10-20 px, near misses 7-30 px off, gross outliers.
import random, math, sys
H = [[4.5663421375731392, 0.13277587806759031, -566.39993060908751],
     [1.0716655877084331, 2.9098554624375348, -349.19085622748565],
     [0.0055600501458398744, 0.00011047941262746575, 1]]
def ap(x):
    p = [H[r][0]*x[0] + H[r][1]*x[1] + H[r][2] for r in range(3)]; return (p[0]/p[2], p[1]/p[2])
def add2(a, b): return (a[0]+b[0], a[1]+b[1])
def scene(kind, seed):
    rng = random.Random(seed)
    U = rng.uniform
    nz = lambda s: (rng.gauss(0, s), rng.gauss(0, s))
    rows = []
    def add(a, b, l): rows.append((a[0], a[1], b[0], b[1], l))
    def gross():
        x2 = (U(150, 520), U(40, 420)); f = ap(x2)
        while True:
            x1 = (U(50, 500), U(10, 450))
            if math.hypot(x1[0]-f[0], x1[1]-f[1]) >= 40: break
        add(x1, x2, 0)
    f = kind.split(':')
    if f[0] == 'clusters':  # clusters:n_in:n_cl:size:n_out:noise
        n_in, n_cl, size, n_out = map(int, f[1:5]); noise = float(f[5])
        for _ in range(n_in):
            x2 = (U(150, 520), U(40, 420)); add(add2(ap(x2), nz(noise)), x2, 1)
        for _ in range(n_cl):
            c = (U(150, 520), U(40, 420)); a = U(0, 2*math.pi); o = U(8, 15); sh = (o*math.cos(a), o*math.sin(a))
            for _ in range(size):
                b = U(0, 2*math.pi); r = U(0, 25); x2 = (c[0] + r*math.cos(b), c[1] + r*math.sin(b))
                add(add2(add2(ap(x2), sh), nz(noise)), x2, 2)
        for _ in range(n_out): gross()
    elif f[0] == 'graflike':  # graflike:n_in:cluster_size:n_near:n_out:noise
        n_in, size, n_near, n_out = map(int, f[1:5]); noise = float(f[5])
        c = (U(200, 470), U(100, 360))
        for k in range(n_in):
            x2 = (c[0] + U(-40, 40), c[1] + U(-40, 40)) if k < 3 else (U(150, 520), U(40, 420))
            add(add2(ap(x2), nz(noise)), x2, 1)
        a = U(0, 2*math.pi); o = U(10, 20); sh = (o*math.cos(a), o*math.sin(a))
        for _ in range(size):
            x2 = (c[0] + U(-30, 30), c[1] + U(-30, 30)); add(add2(add2(ap(x2), sh), nz(noise)), x2, 2)
        for _ in range(n_near):
            x2 = (U(150, 520), U(40, 420)); a = U(0, 2*math.pi); o = U(7, 30)
            add(add2(ap(x2), (o*math.cos(a), o*math.sin(a))), x2, 3)
        for _ in range(n_out): gross()
    rng.shuffle(rows)
    return rows
kind, seed, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
rows = scene(kind, seed)
with open(out + '_pts.txt', 'w') as fo:
    for r in rows: fo.write('%.10f %.10f 1 %.10f %.10f 1 %d\n' % r)
with open(out + '_model.txt', 'w') as fo:
    for r in H: fo.write(' '.join('%.17g' % v for v in r) + '\n')
