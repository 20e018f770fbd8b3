"""Photo retrieval through an index: one aggregated descriptor per mapping photo, searched by faiss.

A query whose pose is unknown (its sparse stage failed) or wrong must find the mapping photos
that see it. Comparing its keypoints with every photo's costs memory and time in proportion to
the number of photos; this index keeps that cost flat. Each photo's local descriptors
(``[N, D]``, L2-normalised) are aggregated into one **VLAD** vector (Jégou et al., CVPR 2010)
over a small visual vocabulary learned at mapping time with faiss' spherical k-means:

    v_c = sum over the descriptors d assigned to word c of (d - word_c)    # [C, D]
    v   = L2(signed_sqrt(L2_per_word(v)))                                  # [C * D]

The vectors sit in a faiss ``IndexFlatIP`` (exact inner-product search: ``F * C * D`` flops
a query, 2 ms at 10,000 photos), serialised into the map's ``photos.npz``
(:mod:`stdloc.photodb`). With enough photos (:data:`WHITENING_PHOTOS_PER_DIM` a dimension)
the vectors can first be **PCA-whitened** (Jégou and Chum, ECCV 2012) to fewer dimensions,
trained on up to :data:`WHITENING_SAMPLE` of the photos' own vectors and L2-normalised
again: the whitening keeps a vocabulary of many words discriminative where raw VLAD vectors
of thousands of photos all look alike (docs/tuning.md, "Routing at 10,000 views"). The
whitening is a faiss ``LinearTransform`` in an ``IndexPreTransform``, serialised with the index.
The query's shortlist is then re-ranked by its keypoints' mutual
nearest neighbours with each shortlisted photo (:func:`stdloc.localize.photos.retrieve_photos`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import faiss
import numpy as np

__all__ = ["GlobalIndex", "build_global_index", "index_photos", "train_vocabulary",
           "train_whitening", "vocabulary_sample", "vlad", "whitening_sample"]

#: Descriptors per photo (its strongest) that the vocabulary is trained on.
VOCABULARY_SAMPLE_PER_PHOTO = 64
#: The most descriptors the vocabulary is trained on in all.
VOCABULARY_SAMPLE_MAX = 100_000
#: The most photos (evenly spread) whose VLAD vectors a whitening is trained on.
WHITENING_SAMPLE = 4000
#: Photos a whitened dimension needs: fewer photos keep the raw VLAD vectors.
WHITENING_PHOTOS_PER_DIM = 2


def train_vocabulary(sample: np.ndarray, num_words: int, seed: int = 0) -> np.ndarray:
    """A visual vocabulary: spherical k-means (faiss) of ``sample`` # [S, D].

    Fewer descriptors than words (a tiny map) give as many words as descriptors.

    Returns:
        Unit-norm words. # [C, D] float32
    """
    sample = np.ascontiguousarray(sample, dtype=np.float32)
    if sample.ndim != 2 or len(sample) == 0:
        raise ValueError(f"train_vocabulary: expected a non-empty [S, D] sample, got shape "
                         f"{sample.shape}")
    words = max(1, min(num_words, len(sample)))
    kmeans = faiss.Kmeans(sample.shape[1], words, niter=20, seed=seed, spherical=True,
                          verbose=False, min_points_per_centroid=1,
                          max_points_per_centroid=1 << 20)
    kmeans.train(sample)
    return np.ascontiguousarray(kmeans.centroids, dtype=np.float32)


def vlad(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """The VLAD vector of one image's descriptors # [N, D] over ``vocabulary`` # [C, D]
    (module docstring; all zeros for no descriptors). # [C * D] float32"""
    desc = np.asarray(descriptors, dtype=np.float32)
    words, dim = vocabulary.shape
    out = np.zeros((words, dim), dtype=np.float32)
    if len(desc):
        nearest = np.argmax(desc @ vocabulary.T, axis=1)  # [N]
        np.add.at(out, nearest, desc - vocabulary[nearest])
        out /= np.linalg.norm(out, axis=1, keepdims=True).clip(1e-12)
        out = np.sign(out) * np.sqrt(np.abs(out))
        out /= max(float(np.linalg.norm(out)), 1e-12)
    return out.reshape(-1)


@dataclass(frozen=True, eq=False)
class GlobalIndex:
    """The mapping photos' VLAD vectors in a faiss index (module docstring).

    Attributes:
        vocabulary: the visual words. # [C, D] float32
        index: inner-product index of the photos' vectors, row ``f`` is photo ``f``.
    """

    vocabulary: np.ndarray
    index: faiss.Index

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def search(self, descriptors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` photos most similar to an image with ``descriptors`` # [N, D].

        Returns:
            ``(photos # [k'] int64, similarities # [k'] float32)``, most similar first.
        """
        k = min(k, len(self))
        if k <= 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        sims, ids = self.index.search(vlad(descriptors, self.vocabulary)[None], k)
        keep = ids[0] >= 0
        return ids[0][keep].astype(np.int64), sims[0][keep]

    def to_bytes(self) -> np.ndarray:
        """The serialised index (``faiss.serialize_index``). # [B] uint8"""
        return np.asarray(faiss.serialize_index(self.index), dtype=np.uint8)

    @classmethod
    def from_bytes(cls, vocabulary: np.ndarray, data: np.ndarray) -> GlobalIndex:
        """Inverse of :meth:`to_bytes` (raises ``ValueError`` on a dimension mismatch)."""
        index = faiss.deserialize_index(np.ascontiguousarray(data, dtype=np.uint8))
        if index.d != vocabulary.size:
            raise ValueError(f"retrieval index of dimension {index.d}, but the vocabulary "
                             f"{vocabulary.shape} gives {vocabulary.size}")
        return cls(np.ascontiguousarray(vocabulary, dtype=np.float32), index)


def whitening_sample(photos: Iterable[np.ndarray], vocabulary: np.ndarray, num_photos: int
                     ) -> np.ndarray:
    """The VLAD vectors a whitening is trained on: every ``ceil(num_photos /``
    :data:`WHITENING_SAMPLE` ``)``-th photo's (``photos`` yields one ``[N_f, D]`` array per
    photo). # [S, C * D] float32"""
    step = max(1, math.ceil(num_photos / WHITENING_SAMPLE))
    vectors = [vlad(desc, vocabulary) for f, desc in enumerate(photos) if f % step == 0]
    return np.stack(vectors) if vectors else np.zeros((0, vocabulary.size), np.float32)


def train_whitening(sample: np.ndarray, dims: int) -> faiss.VectorTransform:
    """A PCA whitening of VLAD vectors # [S, C * D] to ``dims`` dimensions (trained as a faiss
    ``PCAMatrix``, eigenvalue power -1/2, kept as its ``LinearTransform``: ``dims x C * D``
    floats; :func:`build_global_index` L2-normalises after it).

    Raises:
        ValueError: ``dims`` not in ``[1, min(S, C * D)]``.
    """
    sample = np.ascontiguousarray(sample, dtype=np.float32)
    if not 1 <= dims <= min(sample.shape):
        raise ValueError(f"train_whitening: {dims} dimensions from a {sample.shape} sample; "
                         f"expected 1 to {min(sample.shape)}")
    pca = faiss.PCAMatrix(sample.shape[1], dims, -0.5)
    pca.train(sample)
    # only the projection: a PCAMatrix also keeps (and serialises) every eigenvector
    out = faiss.LinearTransform(sample.shape[1], dims, True)
    faiss.copy_array_to_vector(faiss.vector_to_array(pca.A), out.A)
    faiss.copy_array_to_vector(faiss.vector_to_array(pca.b), out.b)
    out.is_trained = True
    return out


def build_global_index(photos: Iterable[np.ndarray], vocabulary: np.ndarray,
                       whitening: faiss.VectorTransform | None = None) -> GlobalIndex:
    """The index of every photo's descriptors (``photos`` yields one ``[N_f, D]`` array per
    photo, read one at a time), their VLAD vectors whitened by ``whitening``
    (:func:`train_whitening`) when given."""
    if whitening is None:
        index = faiss.IndexFlatIP(vocabulary.size)
    else:
        index = faiss.IndexPreTransform(faiss.IndexFlatIP(whitening.d_out))
        index.prepend_transform(faiss.NormalizationTransform(whitening.d_out, 2.0))
        index.prepend_transform(whitening)
    batch: list[np.ndarray] = []
    for desc in photos:
        batch.append(vlad(desc, vocabulary))
        if len(batch) == 256:
            index.add(np.stack(batch))
            batch = []
    if batch:
        index.add(np.stack(batch))
    return GlobalIndex(np.ascontiguousarray(vocabulary, dtype=np.float32), index)


def vocabulary_sample(photos: Iterable[np.ndarray], num_photos: int) -> np.ndarray:
    """The descriptors a vocabulary is trained on: the first (strongest) ones of each photo
    (``photos`` yields one ``[N_f, D]`` array per photo, strongest first), up to
    :data:`VOCABULARY_SAMPLE_PER_PHOTO` each and :data:`VOCABULARY_SAMPLE_MAX` in all.
    # [S, D] float32 (``[0, 1]`` for no descriptors)"""
    per_photo = max(1, min(VOCABULARY_SAMPLE_PER_PHOTO,
                           VOCABULARY_SAMPLE_MAX // max(num_photos, 1)))
    # a copy of the rows, not a view: a view keeps each photo's whole array alive
    sample = [np.array(desc[:per_photo], dtype=np.float32) for desc in photos]
    return np.concatenate(sample) if sample else np.zeros((0, 1), np.float32)


def index_photos(photos: Callable[[], Iterable[np.ndarray]], num_photos: int, num_words: int,
                 seed: int = 0, whitened_dims: int | None = None) -> GlobalIndex | None:
    """A vocabulary of ``num_words`` words trained on :func:`vocabulary_sample` and the index
    of every photo, whitened to ``whitened_dims`` dimensions when there are at least
    :data:`WHITENING_PHOTOS_PER_DIM` photos a dimension (module docstring; None: never);
    ``photos()`` yields the photos' descriptors (``[N_f, D]``, strongest first) one at a time
    and is called two or three times. None when there are no descriptors."""
    sample = vocabulary_sample(photos(), num_photos)
    if len(sample) == 0:
        return None
    vocabulary = train_vocabulary(sample, num_words, seed)
    whitening = None
    if whitened_dims and num_photos >= WHITENING_PHOTOS_PER_DIM * whitened_dims:
        vectors = whitening_sample(photos(), vocabulary, num_photos)
        whitening = train_whitening(vectors, min(whitened_dims, *vectors.shape))
    return build_global_index(photos(), vocabulary, whitening)
