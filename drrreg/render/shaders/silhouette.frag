#version 330 core
// Binary silhouette: every covered pixel (or multisample) gets 1.
out float covered;

void main() {
    covered = 1.0;
}
