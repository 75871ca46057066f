from depthbench.bench import main

main()
