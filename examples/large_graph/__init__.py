"""graphkan at graph scale: full-batch and mini-batch node classification on a generated graph.

``python -m examples.large_graph --num-nodes N --avg-degree D --epochs E`` compares a
:class:`graphkan.nn.GraphKANConv` network with PyG's ``GCNConv`` and ``SGConv`` networks on a
contextual stochastic block model (see ``docs/large_graph.md``).
"""
