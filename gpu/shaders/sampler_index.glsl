// Header (// @include sampler_index.glsl): FETCH_ANY(A, N, I, Q) returns texelFetch(A[I], Q, 0) for a
// sampler array A of N samplers and an index I that is the same for every fragment (a loop counter).
// GLSL 4.00 indexes the array directly. GLSL 3.30 (a GL 3.3 context) allows only constant indices, so
// there I is compared with each constant 0..15 (clamped below N: an index past the array is a compile
// error even in a branch never taken); after the compiler unrolls a loop over I these fold away.
// (One line each: GLSL before 4.20 has no line continuation.)
#if __VERSION__ >= 400
#define FETCH_ANY(A, N, I, Q) return texelFetch(A[I], Q, 0);
#else
#define FETCH_ARM(A, N, K, I, Q) if ((I) == K) return texelFetch(A[min(K, (N) - 1)], Q, 0);
#define FETCH_ANY(A, N, I, Q) FETCH_ARM(A, N, 0, I, Q) FETCH_ARM(A, N, 1, I, Q) FETCH_ARM(A, N, 2, I, Q) FETCH_ARM(A, N, 3, I, Q) FETCH_ARM(A, N, 4, I, Q) FETCH_ARM(A, N, 5, I, Q) FETCH_ARM(A, N, 6, I, Q) FETCH_ARM(A, N, 7, I, Q) FETCH_ARM(A, N, 8, I, Q) FETCH_ARM(A, N, 9, I, Q) FETCH_ARM(A, N, 10, I, Q) FETCH_ARM(A, N, 11, I, Q) FETCH_ARM(A, N, 12, I, Q) FETCH_ARM(A, N, 13, I, Q) FETCH_ARM(A, N, 14, I, Q) FETCH_ARM(A, N, 15, I, Q)
#endif
