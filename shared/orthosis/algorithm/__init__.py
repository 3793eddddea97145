"""The algorithm: LDA learners, the ensemble and its kernels, standardisation, the streaming and
batch engines, training of the methods, and armband re-alignment."""
